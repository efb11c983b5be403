"""Synthetic urban maps with known errors."""
