"""Exceptions with messages that name the problem.

Every error a user can cause (a bad file, a bad spacing, a missing view) is an
``XrayReconError``; it subclasses ``ValueError`` so the Slicer logic and plain
Python callers can catch it the usual way, and the command line turns it into
exit code 2 with a one-line message.
"""


class XrayReconError(ValueError):
    """Base class of all input errors of XrayRibLungRecon."""


class InputImageError(XrayReconError):
    """A radiograph cannot be used: unreadable, too small, constant, a 3D volume..."""


class ViewError(InputImageError):
    """The image is the other view (a lateral given as the PA): the message names that cause itself."""


class SpacingError(XrayReconError):
    """A pixel or voxel spacing is zero, negative, NaN or infinite."""


class GeometryError(XrayReconError):
    """Points, masks or images that do not fit the image frame."""


class MaskError(XrayReconError):
    """A mask is empty, the wrong size, or otherwise unusable."""


class ReferenceDataError(XrayReconError):
    """The reference CT cannot be fetched, verified or read."""
