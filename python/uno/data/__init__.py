"""uno.data"""
