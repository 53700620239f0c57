"""Entry points: config -> train -> save."""
