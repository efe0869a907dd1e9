"""Shared helpers: exception types."""
