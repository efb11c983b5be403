"""mapquality inspector (viser web app)."""
