"""mapquality: where a 3D point-cloud map is wrong, and why."""
