"""estimation (see DESIGN.md for what lives here)."""
