"""uno.viz"""
