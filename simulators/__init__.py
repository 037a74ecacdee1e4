"""Valun simulators."""
