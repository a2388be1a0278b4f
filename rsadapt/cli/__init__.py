"""Command-line interface: ``rsadapt VERB ...``. Each verb lives in ``rsadapt/cli/cmd_<verb>.py``."""
