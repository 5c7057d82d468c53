"""One exception family for the SDK; messages name the value and the fix."""


class AbotEdgeError(Exception):
    """Base class of every error the SDK raises on purpose."""


class PackageError(AbotEdgeError):
    """A model package is missing, corrupted or incompatible."""


class ProviderError(AbotEdgeError):
    """An onnxruntime execution provider is not available."""


class InputError(AbotEdgeError):
    """A frame or an argument is unusable."""


class SourceError(AbotEdgeError):
    """A frame source could not be opened or died."""
