"""Errors a user can cause. The CLI prints them as one line and exits 2."""


class RsadaptError(Exception):
    """A user-facing error: bad input, missing file, invalid value. Message is one line naming the culprit."""


class PluginError(RsadaptError):
    """A plugin failed to import or registered something invalid."""


class RegistryError(RsadaptError):
    """Unknown or duplicate model / dataset name."""
