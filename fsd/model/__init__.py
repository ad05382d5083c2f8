"""FSD network modules."""
