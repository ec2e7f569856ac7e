"""uno.model"""
