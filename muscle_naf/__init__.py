"""muscle_naf package."""
