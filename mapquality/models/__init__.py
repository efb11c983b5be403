"""Trained models shipped with mapquality (versioned JSON)."""
