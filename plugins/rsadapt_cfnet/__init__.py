"""rsadapt plugin: cfnet (under construction)."""
