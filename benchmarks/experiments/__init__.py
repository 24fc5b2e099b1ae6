"""One-off studies behind a default or a design choice."""
