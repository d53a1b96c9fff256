"""Typed errors raised by core; the add-on and CLI turn them into one-line messages."""


class ARSceneError(Exception):
    """Base of every error the user can fix by changing the input."""


class FootageError(ARSceneError):
    """The footage is missing, unreadable, corrupt or too short."""


class TrackingError(ARSceneError):
    """The camera could not be solved from the footage (the message says why)."""


class PointCloudError(ARSceneError):
    """A point file is missing, malformed or unsupported."""


class GalleryError(ARSceneError):
    """A gallery folder or entry is missing, broken or of a newer schema."""


class GallerySizeError(GalleryError):
    """A mesh comes out at no real object's size in its unit; `size_m` lets each front end name its own remedy."""

    def __init__(self, message: str, size_m: float):
        super().__init__(message)
        self.size_m = size_m


class GalleryEntryExistsError(GalleryError):
    """An add would overwrite an entry; `entry_id` and `name` (the existing one's) let each front end name its remedy."""

    def __init__(self, message: str, entry_id: str, name: str):
        super().__init__(message)
        self.entry_id, self.name = entry_id, name


class SidecarError(ARSceneError):
    """A phone capture sidecar is malformed or does not match the footage."""


class Cancelled(Exception):
    """The user cancelled a running job; nothing was written."""
