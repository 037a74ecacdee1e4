"""Valun services."""
