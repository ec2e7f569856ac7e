"""uno.eval"""
