"""rsadapt plugin: hmsmnet (under construction)."""
