"""rsadapt plugin: gwc_timm (under construction)."""
