"""Radiograph input: one type for PA and lateral images from any common file format.

``load_radiograph`` reads PNG/JPEG/TIFF (8 or 16 bit, colour to grey), DICOM CR/DX
(spacing from ``PixelSpacing`` or ``ImagerPixelSpacing``, ``PatientOrientation``
applied, ``MONOCHROME1`` shown with bone bright) and NRRD/MHA/NIfTI (2D, or 3D with
one slice). Every image comes out in the convention of ``geometry.md``: lungs dark,
bone bright, rows toward the feet, PA columns toward the patient's left and lateral
columns toward the back.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import InputImageError, SpacingError
from .geometry import check_spacing, resample_image

logger = logging.getLogger(__name__)

PA = "PA"
LATERAL = "lateral"
VIEWS = (PA, LATERAL)
MIN_SIZE_PX = 64
DEFAULT_SPACING_MM = 1.0  # an image without spacing gets this, with a warning (geometry.md)
TYPICAL_RIB_SPACING_MM = 23.0  # vertical distance between the lateral arcs of consecutive adult ribs
RIB_SPACINGS_PER_IMAGE_HEIGHT = 16.0  # a PA chest image is about 16 rib spacings high (35-43 cm detectors)
CHEST_IMAGE_HEIGHT_MM = RIB_SPACINGS_PER_IMAGE_HEIGHT * TYPICAL_RIB_SPACING_MM

RASTER_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
DICOM_SUFFIXES = (".dcm", ".dicom", ".ima", "")
VOLUME_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd", ".nii", ".nii.gz")

# The patient direction each image axis must point to (geometry.md):
# (direction of increasing column, direction of increasing row).
EXPECTED_ORIENTATION = {PA: ("L", "F"), LATERAL: ("P", "F")}
OPPOSITE = {"L": "R", "R": "L", "A": "P", "P": "A", "H": "F", "F": "H"}


@dataclass
class Radiograph:
    """A projection radiograph in the project's convention.

    ``pixels`` is float32 (rows, columns), brighter = more attenuation;
    ``spacing_mm`` is (row spacing, column spacing); ``view`` is ``"PA"`` or
    ``"lateral"``; ``source`` says where it came from; ``history`` lists what was
    done to it on the way in (flips, inversion) and ``warnings`` what the user
    should know (e.g. a spacing that was guessed).
    """

    pixels: np.ndarray
    spacing_mm: tuple[float, float]
    view: str
    source: str = ""
    history: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.view = normalize_view(self.view)
        spacing = np.broadcast_to(check_spacing(self.spacing_mm, f"{self.view} pixel spacing"), (2,))
        self.spacing_mm = (float(spacing[0]), float(spacing[1]))
        self.pixels = np.asarray(self.pixels, dtype=np.float32)
        check_pixels(self.pixels, self.source or f"{self.view} image")

    @property
    def shape(self) -> tuple[int, int]:
        return self.pixels.shape

    @property
    def size_mm(self) -> tuple[float, float]:
        """Physical (height, width) in mm."""
        return (self.shape[0] * self.spacing_mm[0], self.shape[1] * self.spacing_mm[1])

    def is_at_spacing(self, spacing_mm: float) -> bool:
        """Whether both pixel spacings already equal ``spacing_mm``."""
        return all(abs(s - spacing_mm) <= 1e-9 * spacing_mm for s in self.spacing_mm)

    def inverted(self) -> Radiograph:
        """A copy with the intensities reversed (for images stored with the lungs bright)."""
        pixels = float(self.pixels.max()) + float(self.pixels.min()) - self.pixels
        return replace(self, pixels=pixels, history=self.history + ["inverted (lungs were stored bright)"],
                       warnings=list(self.warnings))

    def mirrored(self) -> Radiograph:
        """A copy mirrored left-right (e.g. a lateral with the sternum on the right)."""
        return replace(self, pixels=self.pixels[:, ::-1], history=self.history + ["mirrored left-right on request"],
                       warnings=list(self.warnings))

    def burned_in_masked(self) -> Radiograph:
        """This radiograph with a bright frame (collimation, padding) and burned-in text or markers painted over
        (``burned_in_masks``): a frame takes the image's dark background, a label the median of its surroundings,
        so neither sets the intensity range the stages normalise to nor encloses the air outside the body. The
        radiograph itself when there is neither."""
        frame, labels = burned_in_masks(self.pixels)
        if not frame.any() and not labels.any():
            return self
        pixels = self.pixels.copy()
        notes = []
        if frame.any():
            pixels[frame] = np.percentile(self.pixels[~frame], 0.5)
            notes.append(f"a bright frame ({100 * frame.mean():.1f} % of the image)")
        if labels.any():
            pixels = _painted_over(pixels, labels)
            notes.append(f"burned-in labels ({int(labels.sum())} px)")
        return replace(self, pixels=pixels, history=self.history + [f"painted over {' and '.join(notes)}"],
                       warnings=list(self.warnings))

    def resampled(self, spacing_mm: float) -> Radiograph:
        """A copy resampled to an isotropic ``spacing_mm`` (top-left edge kept)."""
        if self.is_at_spacing(spacing_mm):
            return replace(self, pixels=self.pixels.copy(), history=list(self.history), warnings=list(self.warnings))
        pixels = resample_image(self.pixels, self.spacing_mm, (spacing_mm, spacing_mm))
        history = self.history + [f"resampled from {self.spacing_mm} to {spacing_mm:g} mm"]
        try:
            return replace(self, pixels=pixels, spacing_mm=(spacing_mm, spacing_mm), history=history,
                           warnings=list(self.warnings))
        except InputImageError as exc:
            raise InputImageError(f"after resampling to {spacing_mm:g} mm: {exc}") from exc


SATURATED_SHARE = 0.02  # a pixel within this share of the range below the maximum is saturated (JPEG keeps ~1 %)
FRAME_LINE_SHARE = 0.9  # an edge row or column belongs to a bright frame when this share of it is saturated
FRAME_MAX_SHARE = 0.25  # a frame is at most this share of the image's height or width thick
LABEL_MAX_SHARE = 0.02  # a burned-in label (text, a side marker) covers at most this share of the image
LABEL_MIN_PX = 12  # ... and at least this many pixels (a letter's strokes; single saturated pixels are noise)
LABEL_PLATEAU = 0.005  # ... its core is flat at the maximum (within this share of the range; anatomy rolls off)
LABEL_JUMP = 0.25  # ... and it stands this share of the range above its surroundings (text on air or soft tissue)
LABEL_HALO_PX = 2  # JPEG ringing around a label, painted over with it


def _bright_frame(pixels: np.ndarray, saturated: np.ndarray, step: float) -> np.ndarray:
    """Bool mask of the edge rows and columns, from each side inward, that are at least ``FRAME_LINE_SHARE``
    saturated (a collimator's unexposed band or white padding) and end in a step: the next line's median is
    ``step`` below the maximum (a ramp or bright anatomy fades out). None on a side where the saturated lines
    reach ``FRAME_MAX_SHARE`` of the image."""
    frame = np.zeros(saturated.shape, bool)
    high = float(pixels.max())
    for axis in (0, 1):
        share = saturated.mean(axis=1 - axis)
        limit = int(FRAME_MAX_SHARE * saturated.shape[axis])
        for order in (np.arange(limit), saturated.shape[axis] - 1 - np.arange(limit)):
            depth = int(np.cumprod(share[order] >= FRAME_LINE_SHARE).sum())
            if depth == 0 or depth == limit:  # none, or saturated that deep in: bright anatomy, not a frame
                continue
            inside = np.take(pixels, order[depth], axis=axis)
            if np.median(inside) > high - step:
                continue
            if axis == 0:
                frame[order[:depth], :] = True
            else:
                frame[:, order[:depth]] = True
    return frame


def _around(box: tuple, pad: int = 4) -> tuple:
    """The slices of a ``find_objects`` box grown by ``pad`` px (clipped at 0; slicing clips the far end)."""
    return tuple(slice(max(0, part.start - pad), part.stop + pad) for part in box)


def burned_in_masks(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bright frame, burned-in labels): bool masks of what is not anatomy on a bone-bright radiograph. Labels are
    small saturated blobs whose core is flat at the maximum and that stand out sharply from their surroundings
    (clipped anatomy, e.g. the shoulders of a lateral view, rolls off into bright surroundings and is kept)."""
    from scipy import ndimage

    low, high = float(pixels.min()), float(pixels.max())
    span = high - low
    empty = np.zeros(pixels.shape, bool)
    if span <= 0:
        return empty, empty
    saturated = pixels >= high - SATURATED_SHARE * span
    frame = _bright_frame(pixels, saturated, LABEL_JUMP * span)
    components, _ = ndimage.label(saturated & ~frame, np.ones((3, 3), bool))
    labels = empty.copy()
    for index, box in enumerate(ndimage.find_objects(components), start=1):
        grown = _around(box)
        blob = components[grown] == index
        if not LABEL_MIN_PX <= blob.sum() <= LABEL_MAX_SHARE * pixels.size:
            continue
        values = pixels[grown]
        ring = ndimage.binary_dilation(blob, iterations=3) & ~blob & (components[grown] == 0) & ~frame[grown]
        if (not ring.any() or np.median(values[blob]) < high - LABEL_PLATEAU * span
                or np.median(values[ring]) > high - LABEL_JUMP * span):
            continue
        labels[grown] |= ndimage.binary_dilation(blob, iterations=LABEL_HALO_PX)
    return frame, labels & ~frame


def _painted_over(pixels: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """``pixels`` with each connected label replaced by the median of the pixels just around it."""
    from scipy import ndimage

    components, _ = ndimage.label(labels, np.ones((3, 3), bool))
    for index, box in enumerate(ndimage.find_objects(components), start=1):
        grown = _around(box)
        blob = components[grown] == index
        ring = ndimage.binary_dilation(blob, iterations=2) & ~labels[grown]
        window = pixels[grown]
        window[blob] = np.median(window[ring]) if ring.any() else np.median(pixels[~labels])
    return pixels


def normalize_view(view: str) -> str:
    """``"PA"`` or ``"lateral"`` from any common spelling (pa, AP, lat, LATERAL...)."""
    key = str(view).strip().lower()
    if key in ("pa", "ap", "frontal"):
        return PA
    if key in ("lateral", "lat", "ll", "rl", "side"):
        return LATERAL
    raise InputImageError(f"unknown view {view!r}: use 'PA' or 'lateral'")


def normalized_pixels(image: np.ndarray, what: str, percentiles=(0.5, 99.5)) -> np.ndarray:
    """A 2D image mapped to [0, 1] between two percentiles (float64); blank or non-2D is an error."""
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2:
        raise InputImageError(f"the {what} must be 2D, got shape {image.shape}")
    low, high = np.percentile(image, percentiles)
    if not high > low:
        raise InputImageError(f"the {what} has no contrast (it is blank)")
    return np.clip((image - low) / (high - low), 0.0, 1.0)


def check_pixels(pixels: np.ndarray, name: str) -> None:
    """Raise ``InputImageError`` if ``pixels`` is not a usable 2D radiograph."""
    if pixels.ndim != 2:
        raise InputImageError(f"{name}: expected a 2D image, got an array of shape {pixels.shape}")
    if min(pixels.shape) < MIN_SIZE_PX:
        raise InputImageError(
            f"{name}: image is {pixels.shape[1]} x {pixels.shape[0]} px, smaller than {MIN_SIZE_PX} px"
        )
    finite = np.isfinite(pixels)
    if not finite.all():
        raise InputImageError(f"{name}: {int((~finite).sum())} pixels are NaN or infinite")
    if float(pixels.max()) == float(pixels.min()):
        raise InputImageError(f"{name}: image is constant (every pixel is {float(pixels.min()):g})")


def load_radiograph(path, view: str, spacing_mm=None, invert: bool = False, flip_columns: bool = False) -> Radiograph:
    """Read a radiograph file into a ``Radiograph`` of the given ``view``.

    ``spacing_mm`` (a number or (row, col)) overrides the file's spacing; without it
    and without spacing in the file, 1 mm is used with a warning. ``invert`` says the
    file stores the lungs bright (MONOCHROME1 exported without inversion);
    ``flip_columns`` mirrors the image left-right (e.g. a lateral with the sternum on
    the right).
    """
    view = normalize_view(view)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputImageError(f"{view} image file not found: {path}")
    if os.path.isdir(path):
        raise InputImageError(f"{view} image path is a folder, not a file: {path}")
    reader = _reader_for(path)
    try:
        pixels, file_spacing, history, orientation = reader(path)
    except InputImageError:
        raise
    except Exception as exc:  # any decoder failure: name the file and the reason
        raise InputImageError(f"cannot read {view} image {path}: {exc}") from exc
    warnings = []
    pixels, flips = apply_patient_orientation(pixels, orientation, view, path)
    history += flips
    if file_spacing is not None and any(step.startswith("transposed") for step in flips):
        file_spacing = tuple(file_spacing)[::-1]
    spacing = _choose_spacing(spacing_mm, file_spacing, view, path, warnings)
    radiograph = Radiograph(np.ascontiguousarray(pixels, dtype=np.float32), spacing, view, path, history, warnings)
    if invert:
        radiograph = radiograph.inverted()
    if flip_columns:
        radiograph = radiograph.mirrored()
    radiograph = radiograph.burned_in_masked()
    if not invert and not flip_columns:
        radiograph.warnings.extend(appearance_warnings(radiograph))
    for message in radiograph.warnings:
        logger.warning(message)
    return radiograph


def _choose_spacing(override, file_spacing, view, path, warnings) -> tuple[float, float]:
    if override is not None:
        return tuple(np.broadcast_to(check_spacing(override, f"{view} pixel spacing"), (2,)))
    if file_spacing is not None:
        try:
            return tuple(np.broadcast_to(check_spacing(file_spacing, f"{view} pixel spacing in {path}"), (2,)))
        except SpacingError as exc:
            raise SpacingError(f"{exc}; give the real spacing with --spacing") from exc
    warnings.append(
        f"{view} image {os.path.basename(path)} has no pixel spacing; using {DEFAULT_SPACING_MM:g} mm "
        "(give the real spacing with --spacing for correct sizes in mm)"
    )
    return (DEFAULT_SPACING_MM, DEFAULT_SPACING_MM)


def spacing_from_height(pixels: np.ndarray) -> float:
    """The pixel spacing (mm) that makes an image without one ``CHEST_IMAGE_HEIGHT_MM`` high: the scale the lung
    fields are segmented at when no spacing is known. Uniform bands only above and below the image
    (``uniform_frame``: an export letterboxed to its aspect ratio, as bob.med.tb's padded CXR) are not counted; a
    frame on all four sides is (a border drawn over the image or a collimator's edge: the detector's height stays)."""
    frame = uniform_frame(pixels)
    rows = np.shape(pixels)[0]
    if frame.all(axis=0).any():  # whole edge columns too: a frame all round
        return CHEST_IMAGE_HEIGHT_MM / rows
    return CHEST_IMAGE_HEIGHT_MM / (int((~frame).any(axis=1).sum()) or rows)


FRAME_SHARE = 0.995  # a padding row or column has this share of its pixels exactly at the image's darkest value


def uniform_frame(pixels: np.ndarray) -> np.ndarray:
    """Bool mask of the rows and columns along the image's edges that are (``FRAME_SHARE``) exactly at its darkest
    value: padding added by an export. A 60 px black frame on a 360 px simulation drew the mean below the lungs and
    both seeds into the frame; outside air in a radiograph is noisy, never a whole uniform row."""
    at_floor = np.asarray(pixels) == np.min(pixels)

    def from_edges(flags):
        """The runs of True at either end of ``flags``."""
        if flags.all():
            return flags.copy()
        keep = np.zeros_like(flags)
        keep[:int(np.argmax(~flags))] = True
        keep[len(flags) - int(np.argmax(~flags[::-1])):] = True
        return keep

    rows = from_edges(at_floor.mean(axis=1) >= FRAME_SHARE)
    cols = from_edges(at_floor.mean(axis=0) >= FRAME_SHARE)
    return rows[:, None] | cols[None, :]


def _number_or_nan(text: str) -> float:
    """A header value as a float; NaN when it is not a number (reported by ``_choose_spacing``)."""
    try:
        return float(text)
    except ValueError:
        return math.nan


def _reader_for(path: str):
    lower = path.lower()
    if lower.endswith(RASTER_SUFFIXES):
        return _read_raster
    if lower.endswith(VOLUME_SUFFIXES):
        return _read_itk_image
    with open(path, "rb") as handle:
        head = handle.read(132)
    if head[128:132] == b"DICM" or lower.endswith(DICOM_SUFFIXES[:-1]):
        return _read_dicom
    if head.startswith(b"\x89PNG") or head[:3] == b"\xff\xd8\xff" or head[:4] in (b"II*\x00", b"MM\x00*"):
        return _read_raster
    raise InputImageError(
        f"cannot read {path}: unknown file type (use PNG, JPEG, TIFF, DICOM, NRRD, MHA or NIfTI)"
    )


def _to_grey(array: np.ndarray) -> tuple[np.ndarray, list[str]]:
    if array.ndim == 3 and array.shape[2] in (3, 4):
        rgb = array[..., :3].astype(np.float32)
        return rgb @ np.array([0.299, 0.587, 0.114], np.float32), ["colour converted to grey (luma)"]
    if array.ndim == 3 and array.shape[2] == 2:  # grey + alpha
        return array[..., 0].astype(np.float32), []
    return array.astype(np.float32), []


def _read_raster(path: str):
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            image.load()
            if image.mode == "P":
                image = image.convert("RGB")
            array = np.array(image)
    except UnidentifiedImageError as exc:
        raise InputImageError(f"cannot read {path}: not a valid image file") from exc
    pixels, history = _to_grey(array)
    return pixels, None, history, None


def _read_itk_image(path: str):
    import SimpleITK as sitk

    try:
        image = sitk.ReadImage(path)
    except RuntimeError as exc:
        raise InputImageError(f"cannot read {path}: {str(exc).strip().splitlines()[-1]}") from exc
    history = []
    if image.GetNumberOfComponentsPerPixel() > 1:
        array = sitk.GetArrayFromImage(image)
        pixels, history = _to_grey(array.reshape(array.shape[-3:] if array.ndim == 4 else array.shape))
        if pixels.ndim == 3:
            raise InputImageError(f"{path}: a multi-slice colour volume is not a radiograph")
        return pixels, image.GetSpacing()[:2][::-1], history, None
    size = image.GetSize()
    if image.GetDimension() == 2:
        return sitk.GetArrayFromImage(image).astype(np.float32), image.GetSpacing()[::-1], history, None
    if image.GetDimension() != 3:
        raise InputImageError(f"{path}: a {image.GetDimension()}D image is not a radiograph")
    thin = [axis for axis in range(3) if size[axis] == 1]
    if not thin:
        raise InputImageError(
            f"{path}: a 3D volume with {size[2]} slices of {size[0]} x {size[1]} px; "
            "a radiograph must be 2D or have exactly one slice"
        )
    normal = thin[-1]
    in_plane = [axis for axis in range(3) if axis != normal]  # ITK axes (x, y) in plane: columns, rows
    array = np.squeeze(sitk.GetArrayFromImage(image), axis=2 - normal).astype(np.float32)
    spacing = image.GetSpacing()
    direction = np.array(image.GetDirection()).reshape(3, 3)
    orientation = tuple(_lps_letter(direction[:, axis]) for axis in in_plane)
    if not {letter for letter in orientation} & {"H", "F"}:
        orientation = None  # an axial slice (e.g. the default direction) says nothing about the view
    history.append(f"one slice of a 3D volume (ITK axis {normal} dropped)")
    return array, (spacing[in_plane[1]], spacing[in_plane[0]]), history, orientation


def _lps_letter(vector) -> str:
    """The patient direction (L, P, H / R, A, F) a unit vector in LPS points to most."""
    axis = int(np.argmax(np.abs(vector)))
    positive = "LPH"[axis]
    return positive if vector[axis] > 0 else OPPOSITE[positive]


def _read_dicom(path: str):
    import SimpleITK as sitk

    reader = sitk.ImageFileReader()
    reader.SetFileName(path)
    try:
        reader.ReadImageInformation()
        image = reader.Execute()
    except RuntimeError as exc:
        raise InputImageError(f"cannot read DICOM file {path}: {str(exc).strip().splitlines()[-1]}") from exc

    def tag(key):
        return reader.GetMetaData(key).strip() if reader.HasMetaDataKey(key) else ""

    array = sitk.GetArrayFromImage(image)
    if array.ndim == 3 and image.GetNumberOfComponentsPerPixel() == 1:
        if array.shape[0] != 1:
            raise InputImageError(f"{path}: DICOM with {array.shape[0]} frames; a radiograph must have one")
        array = array[0]
    elif array.ndim == 4:
        array = array[0]
    pixels, history = _to_grey(array)
    spacing = None
    for key, name in (("0028|0030", "PixelSpacing"), ("0018|1164", "ImagerPixelSpacing")):
        text = tag(key)
        if text:
            spacing = tuple(_number_or_nan(v) for v in text.replace(",", "\\").split("\\") if v.strip())[:2]
            history.append(f"spacing from DICOM {name} {text!r}")  # checked by _choose_spacing (--spacing wins)
            break
    if tag("0028|0004").upper() == "MONOCHROME1":
        # SimpleITK (GDCM) already maps MONOCHROME1 to bone-bright values.
        history.append("MONOCHROME1: shown with bone bright")
    orientation = None
    text = tag("0020|0020")
    if text:
        parts = [p.strip().upper() for p in text.split("\\")]
        if len(parts) == 2 and all(parts):
            orientation = tuple(parts)
    return pixels, spacing, history, orientation


def apply_patient_orientation(pixels, orientation, view, path=""):
    """Flip/transpose ``pixels`` so that they follow ``EXPECTED_ORIENTATION[view]``.

    ``orientation`` is (direction of increasing column, direction of increasing
    row) as in DICOM ``PatientOrientation`` (e.g. ``("L", "F")``), or ``None``.
    Raises ``InputImageError`` when the orientation says the image is of the other
    view (a lateral given as PA).
    """
    if orientation is None:
        return pixels, []
    col_dir, row_dir = (part[0] for part in orientation)
    expected_col, expected_row = EXPECTED_ORIENTATION[view]
    history = []
    lateral_axis = {"A", "P"}
    frontal_axis = {"L", "R"}
    if {col_dir, row_dir} <= {"H", "F", "L", "R", "A", "P"} and col_dir in ("H", "F"):
        pixels = pixels.T
        col_dir, row_dir = row_dir, col_dir
        history.append("transposed (PatientOrientation has rows across the body)")
    wrong = lateral_axis if view == PA else frontal_axis
    if col_dir in wrong:
        other = LATERAL if view == PA else PA
        text = "\\".join(orientation)
        raise InputImageError(
            f"{path}: PatientOrientation {text} is that of a {other} image, "
            f"but it was given as the {view} image"
        )
    if col_dir == OPPOSITE.get(expected_col):
        pixels = pixels[:, ::-1]
        history.append(f"columns flipped (PatientOrientation column direction {col_dir})")
    if row_dir == OPPOSITE.get(expected_row):
        pixels = pixels[::-1, :]
        history.append(f"rows flipped (PatientOrientation row direction {row_dir})")
    return pixels, history


def save_radiograph(path, radiograph: Radiograph) -> None:
    """Write a radiograph: 16-bit PNG (no spacing in the file) or NRRD/MHA/NIfTI (with spacing)."""
    path = os.fspath(path)
    pixels = radiograph.pixels
    if path.lower().endswith(".png"):
        from PIL import Image

        low, high = float(pixels.min()), float(pixels.max())
        if low >= 0 and high <= 65535 and np.allclose(pixels, np.round(pixels)):
            values = pixels.astype(np.uint16)
        else:
            values = np.round((pixels - low) / max(high - low, 1e-12) * 65535).astype(np.uint16)
        Image.fromarray(values).save(path)
        return
    import SimpleITK as sitk

    whole = float(pixels.min()) >= 0 and float(pixels.max()) <= 65535 and np.array_equal(pixels, np.round(pixels))
    image = sitk.GetImageFromArray(pixels.astype(np.uint16 if whole else np.float32))
    image.SetSpacing((radiograph.spacing_mm[1], radiograph.spacing_mm[0]))
    sitk.WriteImage(image, path, True)


def save_mask_png(path, mask: np.ndarray) -> None:
    """Write a binary mask as an 8-bit PNG with values 0 and 255."""
    from PIL import Image

    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8)).save(os.fspath(path))


def load_mask_png(path, shape=None) -> np.ndarray:
    """Read a binary mask PNG (any non-zero pixel is inside); check its shape if given."""
    from PIL import Image

    from .errors import MaskError

    try:
        with Image.open(os.fspath(path)) as image:
            array = np.array(image.convert("L"))
    except (OSError, ValueError) as exc:
        raise MaskError(f"cannot read mask {path}: {exc}") from exc
    if shape is not None and array.shape != tuple(shape):
        raise MaskError(f"mask {path} is {array.shape[1]} x {array.shape[0]} px, the image is {shape[1]} x {shape[0]}")
    return array > 0


SAME_PICTURE_CORRELATION = 0.97  # thumbnails this alike are one picture (a PA and a lateral view: ~0.65)


def _thumbnail(pixels: np.ndarray) -> np.ndarray:
    """64 x 64 standardized thumbnail (zero mean, unit deviation) for comparing two pictures."""
    from skimage.transform import resize

    small = resize(pixels.astype(np.float64), (64, 64), anti_aliasing=True)
    return (small - small.mean()) / (small.std() + 1e-12)


def check_distinct_views(pa: Radiograph, lateral: Radiograph) -> None:
    """Raise ``InputImageError`` when the lateral image is the PA picture again (itself, a copy or its mirror
    image): a single view given twice cannot be reconstructed in 3D."""
    a, b = _thumbnail(pa.pixels), _thumbnail(lateral.pixels)
    correlation = max(float((a * b).mean()), float((a * b[:, ::-1]).mean()))
    if correlation >= SAME_PICTURE_CORRELATION:
        raise InputImageError(f"the lateral image {os.path.basename(lateral.source) or ''} is the same picture as the "
                              f"PA image {os.path.basename(pa.source) or ''} (correlation {correlation:.3f}): "
                              "a single view is not enough, give the lateral view")


def _band_mean(image: np.ndarray, rows: tuple[float, float], cols: tuple[float, float]) -> float:
    r0, r1 = (int(round(f * image.shape[0])) for f in rows)
    c0, c1 = (int(round(f * image.shape[1])) for f in cols)
    return float(np.median(image[r0:r1, c0:c1]))


def _column_profile(image: np.ndarray, rows: tuple[float, float]) -> np.ndarray:
    """Median of each column over the row band ``rows`` (fractions of the height), smoothed over 3 % of the width."""
    from scipy import ndimage

    r0, r1 = (int(round(f * image.shape[0])) for f in rows)
    return ndimage.uniform_filter1d(np.median(image[r0:r1], axis=0), max(1, int(0.03 * image.shape[1])))


def body_midline(profile: np.ndarray) -> int:
    """The column about which a PA chest's column profile is most mirror-symmetric over 30 % of the width either
    side (searched over the middle 40 %): the patient's midline whatever the image's polarity and however
    off-centre the patient lies."""
    width = len(profile)
    half = int(0.3 * width)  # both lungs: a lung's own dark valley is symmetric over a narrower window only
    best, best_score = width // 2, -np.inf
    for centre in range(half, width - half + 1):
        left, right = profile[centre - half:centre][::-1], profile[centre:centre + half]
        if left.std() == 0 or right.std() == 0:
            continue
        score = float(np.corrcoef(left, right)[0, 1])
        if score > best_score:
            best, best_score = centre, score
    return best


def _span_mean(profile: np.ndarray, centre: int, span: tuple[float, float]) -> float:
    """Mean of ``profile`` over ``centre + span`` (fractions of the width; clipped to the image)."""
    width = len(profile)
    a, b = sorted(int(round(centre + f * width)) for f in span)
    a, b = max(0, a), min(width, max(b, a + 1))
    return float(profile[a:b].mean())


def appearance_warnings(radiograph: Radiograph) -> list[str]:
    """Warnings when a radiograph looks inverted or mirrored (a cheap check on broad bands).

    PA, about the patient's midline (``body_midline``, so an off-centre patient is measured right): the
    mediastinum and spine (5 % of the width either side) are brighter than the lung bands 15-30 % beside
    them, and the heart makes the band 5-20 % right of the midline (the patient's left, rows 40-55 %)
    brighter than the same band left of it. Lateral: the spine side (posterior, the image's right) is
    brighter than the sternum side.
    """
    image = radiograph.pixels
    name = os.path.basename(radiograph.source) or radiograph.view
    found = []
    if radiograph.view == PA:
        profile = _column_profile(image, (0.3, 0.6))
        midline = body_midline(profile)
        centre = _span_mean(profile, midline, (-0.05, 0.05))
        lungs = 0.5 * (_span_mean(profile, midline, (-0.3, -0.15)) + _span_mean(profile, midline, (0.15, 0.3)))
        heart_rows = _column_profile(image, (0.4, 0.55))
        if centre < lungs:
            found.append(f"PA image {name} looks inverted (the lungs are brighter than the mediastinum); "
                         "use --invert if it stores the lungs bright")
        elif _span_mean(heart_rows, midline, (0.05, 0.2)) < 0.95 * _span_mean(heart_rows, midline, (-0.2, -0.05)):
            found.append(f"PA image {name} may be mirrored (the heart shadow is on the image's left): "
                         "check the orientation (or dextrocardia)")
    else:
        front = _band_mean(image, (0.3, 0.6), (0.1, 0.35))
        back = _band_mean(image, (0.3, 0.6), (0.65, 0.9))
        if front > back * 1.05:
            found.append(f"lateral image {name} may be mirrored or inverted (the sternum side is brighter than "
                         "the spine side); use --flip-lateral or --invert")
    return found
