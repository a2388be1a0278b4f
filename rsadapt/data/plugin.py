"""Built-in dataset kinds (under construction)."""
