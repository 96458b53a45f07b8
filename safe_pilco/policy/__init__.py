"""Policies and what they are judged by: controllers, costs and state features."""
