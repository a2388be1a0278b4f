"""rsadapt plugin: pasmnet (under construction)."""
