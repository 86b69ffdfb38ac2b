"""bicnet."""
