"""uno.train"""
