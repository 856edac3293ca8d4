"""Simulated PA and lateral chest radiographs from a CT, with their ground truth.

Digitally reconstructed radiographs (DRR) with a parallel beam (method.md section 7):
Hounsfield units become linear attenuation (1/mm), the body is separated from the
table and the air around it, and each detector pixel is the line integral of
attenuation along the anterior-posterior (PA view) or right-left (lateral view) axis.
The line integrals are shown like a radiograph: air black, lungs dark, bone bright.

The detector covers the CT's field of view. The image frame (``geometry.md``) is
placed so that the CT's right-anterior-superior corner is the frame origin: a CT
point at RAS ``p`` sits at frame RAS ``p - corner`` (after the optional patient
rotation about the vertical axis through the body's centre).

Ground truth, on the detector grid and in the frame: projected lung masks (any
lung on the ray, and the lung field a radiologist draws, which stops at the heart,
mediastinum, spine and diaphragm), one PA mask per rib, 3D lung and rib labels,
and the lateral border points and PA rib seeds a careful user would click.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

from .errors import InputImageError, ReferenceDataError
from .geometry import ImageFrame, check_spacing, resample_image, resample_mask
from .radiograph import LATERAL, PA, Radiograph

MU_WATER_PER_MM = 0.02  # linear attenuation of water near 60 keV effective energy (1/mm)
BODY_HU = -500.0  # voxels above this, connected to the patient, are the body
BONE_HU = 150.0  # above this HU, bone attenuates more than its density says (photoelectric)
NUMBER_OF_RIBS = 12
TRUE_RIBS_REACHING_FRONT = 10  # ribs 11-12 float: their ends do not form the front border

# Structure-name groups (TotalSegmentator names, as in the reference CT's structures.csv).
# The subclavian arteries arch over the lung apices: a radiologist's lung field includes
# that overlap, so they are vessels but not mediastinum.
MEDIASTINUM = (
    "heart", "atrial_appendage_left", "aorta", "brachiocephalic_trunk", "common_carotid_artery_right",
    "common_carotid_artery_left", "brachiocephalic_vein_left", "brachiocephalic_vein_right", "superior_vena_cava",
    "inferior_vena_cava", "esophagus", "trachea", "thyroid_gland",
)
BELOW_DIAPHRAGM = (
    "spleen", "kidney_right", "kidney_left", "gallbladder", "liver", "stomach", "pancreas",
    "adrenal_gland_right", "adrenal_gland_left", "small_bowel", "duodenum", "colon",
    "portal_vein_and_splenic_vein", "kidney_cyst_left", "kidney_cyst_right", "urinary_bladder", "prostate",
)
BONES = ("sternum", "costal_cartilages", "skull")
BONE_PREFIXES = ("rib_", "vertebrae_", "sacrum", "humerus_", "scapula_", "clavicula_", "femur_", "hip_")
CARDIAC_AND_VESSELS = MEDIASTINUM[:10] + (
    "subclavian_artery_right", "subclavian_artery_left", "pulmonary_vein", "portal_vein_and_splenic_vein",
    "iliac_artery_left", "iliac_artery_right", "iliac_vena_left", "iliac_vena_right",
)
BLOOD_HU = 40.0  # unenhanced blood: chest radiographs are taken without contrast medium
CONTRAST_HU = 500.0  # soft tissue above this (outside labelled bone) is contrast medium
MAX_BONE_HU = 1600.0  # denser than cortical bone: undiluted contrast or metal, clamped
LUNG_LABELS_3D = {"lung_left": 1, "lung_right": 2}


@dataclass
class SimulationSettings:
    """How radiographs are simulated. Lengths in mm, angles in degrees."""

    spacing_mm: float = 0.7  # detector pixel spacing
    rotation_deg: float = 0.0  # patient rotation about the vertical axis (+ turns the patient's left forward)
    noise: float = 0.0  # std of Gaussian noise added to the displayed image, fraction of its range
    photons: float = 0.0  # photons per pixel of the unattenuated beam for quantum noise (0 = none)
    gamma: float = 1.3  # display contrast curve: displayed = normalised line integral ** gamma
    bone_gain: float = 3.0  # extra attenuation of bone per HU above BONE_HU, relative to soft tissue
    mu_water_per_mm: float = MU_WATER_PER_MM
    truth_voxel_mm: float = 1.0  # voxel size of the 3D truth labels in the frame
    seed: int = 0

    def __post_init__(self):
        check_spacing(self.spacing_mm, "detector spacing")
        check_spacing(self.truth_voxel_mm, "truth voxel spacing")
        for name in ("rotation_deg", "noise", "photons", "gamma", "bone_gain"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise InputImageError(f"simulation setting {name} is {value}")
        if self.noise < 0 or self.photons < 0 or self.gamma <= 0 or self.bone_gain < 0:
            raise InputImageError("noise, photons and bone_gain must be >= 0 and gamma > 0")


@dataclass
class CTVolume:
    """A CT and its labels as arrays ``[i, j, k]`` oriented like the image frame.

    ``i`` goes toward the feet, ``j`` toward the patient's left, ``k`` toward the
    back; ``spacing_mm`` is per axis; ``corner_ras`` is the RAS position (mm) of the
    outer corner of voxel (0, 0, 0) (its superior, right, anterior face).
    """

    hu: np.ndarray
    labels: np.ndarray
    spacing_mm: tuple[float, float, float]
    corner_ras: tuple[float, float, float]
    names: dict[int, str]

    def ids(self, names) -> list[int]:
        return [value for value, name in self.names.items() if name in names]

    def bone_ids(self) -> list[int]:
        return [v for v, n in self.names.items() if n in BONES or n.startswith(BONE_PREFIXES)]

    def ids_matching(self, prefix: str, suffix: str = "") -> list[int]:
        return [v for v, n in self.names.items() if n.startswith(prefix) and n.endswith(suffix)]

    def rib_id(self, side: str, number: int) -> int | None:
        found = self.ids([f"rib_{side}_{number}"])
        return found[0] if found else None


@dataclass
class Simulation:
    """Simulated radiographs, their ground truth and the parameters that made them."""

    pa: Radiograph
    lateral: Radiograph
    frame: ImageFrame
    truth_masks: dict[str, np.ndarray]  # name -> bool image (PA or lateral grid)
    rib_masks: dict[str, np.ndarray]  # 'rib_left_3' -> bool PA image
    lungs_3d: np.ndarray  # uint8 frame volume [i, j, k] at truth_voxel_mm
    ribs_3d: np.ndarray  # uint8 frame volume, rib label = n (left) or 12 + n (right)
    lateral_points: dict[str, tuple[float, float]]  # 'P3' -> (row, col) lateral pixel
    rib_seeds: dict[str, tuple[float, float]]  # 'L3' -> (row, col) PA pixel
    meta: dict = field(default_factory=dict)


# --- CT input ---------------------------------------------------------------------

def load_ct(ct_path, labels_path, names: dict[int, str]) -> CTVolume:
    """Read a CT (HU) and its label volume, reoriented to the frame's axis order."""
    import SimpleITK as sitk

    try:
        ct = sitk.DICOMOrient(sitk.ReadImage(str(ct_path)), "LPS")
        labels = sitk.DICOMOrient(sitk.ReadImage(str(labels_path)), "LPS")
    except RuntimeError as exc:
        raise ReferenceDataError(f"cannot read the CT or its labels: {str(exc).strip().splitlines()[-1]}") from exc
    if ct.GetSize() != labels.GetSize():
        raise ReferenceDataError(f"CT size {ct.GetSize()} and label size {labels.GetSize()} differ")
    spacing_xyz = ct.GetSpacing()
    check_spacing(spacing_xyz, "CT voxel spacing")
    # LPS array is [z(S up), y(P), x(L)] -> frame order [i (S down), j (L), k (P)]
    hu = sitk.GetArrayFromImage(ct)[::-1].transpose(0, 2, 1).astype(np.float32)
    lab = sitk.GetArrayFromImage(labels)[::-1].transpose(0, 2, 1)
    origin = np.array(ct.GetOrigin())  # LPS centre of voxel (0,0,0) after DICOMOrient
    sx, sy, sz = spacing_xyz
    top_z = origin[2] + (ct.GetSize()[2] - 1) * sz
    corner_lps = (origin[0] - sx / 2, origin[1] - sy / 2, top_z + sz / 2)
    corner_ras = (-corner_lps[0], -corner_lps[1], corner_lps[2])
    return CTVolume(np.ascontiguousarray(hu), np.ascontiguousarray(lab.astype(np.uint8)),
                    (sz, sx, sy), corner_ras, dict(names))


def body_mask(hu: np.ndarray) -> np.ndarray:
    """The patient: voxels above ``BODY_HU`` in the largest 3D component, holes filled per slice.

    This drops the table, cushions and anything else not touching the body.
    """
    solid = hu > BODY_HU
    solid = ndimage.binary_opening(solid, structure=np.ones((1, 3, 3), bool))
    labels, count = ndimage.label(solid)
    if count == 0:
        raise InputImageError("the CT holds no body (no voxel above -500 HU)")
    sizes = ndimage.sum_labels(np.ones_like(labels, np.uint8), labels, np.arange(1, count + 1))
    body = labels == (1 + int(np.argmax(sizes)))
    for i in range(body.shape[0]):
        body[i] = ndimage.binary_fill_holes(body[i])
    return body


def load_reference_ct(log=print) -> CTVolume:
    """The reference CT of method.md section 7 with its labels (fetched once, then from the cache;
    ``reference_ct.fetch_reference_ct``), loaded by ``load_ct``."""
    from .reference_ct import fetch_reference_ct

    reference = fetch_reference_ct(log=log)
    return load_ct(reference.ct_path, reference.labels_path, reference.label_names())


def remove_contrast_medium(hu: np.ndarray, labels: np.ndarray, ct: CTVolume) -> np.ndarray:
    """Undo intravenous contrast: enhanced blood in labelled heart and vessels, and any
    soft tissue brighter than ``CONTRAST_HU`` outside labelled bone, becomes ``BLOOD_HU``;
    anything denser than cortical bone (``MAX_BONE_HU``) is clamped to it.

    Chest radiographs are taken without contrast medium; left in, the enhanced vessels
    would shine like bone.
    """
    hu = hu.copy()
    blood = np.isin(labels, ct.ids(CARDIAC_AND_VESSELS)) & (hu > BLOOD_HU + 60)
    bolus = (hu > CONTRAST_HU) & ~np.isin(labels, ct.bone_ids())
    hu[blood | bolus] = BLOOD_HU
    return np.minimum(hu, MAX_BONE_HU, out=hu)


def attenuation(hu: np.ndarray, body: np.ndarray, settings: SimulationSettings) -> np.ndarray:
    """Linear attenuation (1/mm) from HU: water-scaled density, bone boosted, zero outside the body."""
    mu = settings.mu_water_per_mm * np.clip(1.0 + hu / 1000.0, 0.0, None)
    mu += settings.mu_water_per_mm * settings.bone_gain * np.clip(hu - BONE_HU, 0.0, None) / 1000.0
    mu[~body] = 0.0
    return mu.astype(np.float32)


def rotate_about_vertical(volume: np.ndarray, angle_deg: float, centre_jk, spacing_jk, order: int) -> np.ndarray:
    """Rotate every axial slice of ``volume[i, j, k]`` by ``angle_deg`` about ``centre_jk`` (voxels).

    Positive angles turn the patient's left side toward the front (anterior), as
    seen from above: R toward A.
    """
    if angle_deg == 0:
        return volume
    theta = math.radians(angle_deg)
    sj, sk = spacing_jk
    # output (j, k) -> input (j, k); physical x = -R ~ j*sj, y = -A ~ k*sk
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s * sk / sj], [s * sj / sk, c]])
    matrix = np.eye(3)
    matrix[1:, 1:] = rot
    centre = np.array([0.0, *centre_jk])
    offset = centre - matrix @ centre
    return ndimage.affine_transform(volume, matrix, offset=offset, order=order, mode="constant", cval=0)


# --- projection and display ---------------------------------------------------------

def line_integrals(mu: np.ndarray, spacing_mm) -> tuple[np.ndarray, np.ndarray]:
    """Parallel-beam line integrals of ``mu[i, j, k]``: PA (along k) and lateral (along j)."""
    return mu.sum(axis=2) * spacing_mm[2], mu.sum(axis=1) * spacing_mm[1]


def to_detector(image: np.ndarray, spacing_ij, detector_mm: float) -> np.ndarray:
    return resample_image(image, spacing_ij, (detector_mm, detector_mm))


def display_radiograph(integral: np.ndarray, settings: SimulationSettings, reference: float, rng) -> np.ndarray:
    """Show line integrals as a radiograph: 16-bit, air black, bone bright.

    Quantum noise (``photons``) acts on the transmitted intensity; the display is
    the normalised line integral raised to ``gamma``, plus Gaussian ``noise``.
    """
    values = integral.astype(np.float64)
    if settings.photons > 0:
        counts = rng.poisson(settings.photons * np.exp(-values))
        values = -np.log(np.maximum(counts, 0.5) / settings.photons)
    shown = np.clip(values / reference, 0.0, 1.0) ** settings.gamma
    if settings.noise > 0:
        shown = shown + rng.normal(0.0, settings.noise, shown.shape)
    return np.round(np.clip(shown, 0.0, 1.0) * 60000.0).astype(np.uint16)


# --- ground truth --------------------------------------------------------------------

def _project_any(mask: np.ndarray, axis: int) -> np.ndarray:
    return mask.any(axis=axis)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    labels, count = ndimage.label(mask)
    if count <= 1:
        return mask
    sizes = ndimage.sum_labels(mask, labels, np.arange(1, count + 1))
    return labels == (1 + int(np.argmax(sizes)))


def lung_field(lung_on_ray: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """The lung field a radiologist draws on one side: visible lung, one filled region."""
    visible = lung_on_ray & ~occluded
    visible = ndimage.binary_opening(visible, iterations=1)
    return ndimage.binary_fill_holes(_largest_component(visible))


def projected_truth(ct: CTVolume, labels: np.ndarray):
    """2D truth on the CT grid: lung masks (PA and lateral), per-rib masks (PA and lateral)
    and the fraction of the lung volume that lies outside the PA lung field."""
    lung_left = np.isin(labels, ct.ids_matching("lung_", "_left"))
    lung_right = np.isin(labels, ct.ids_matching("lung_", "_right"))
    lung = lung_left | lung_right
    spine = ct.ids_matching("vertebrae_") + ct.ids(["sacrum", "spinal_cord"])
    mediastinum = np.isin(labels, ct.ids(MEDIASTINUM) + spine)
    below = np.isin(labels, ct.ids(BELOW_DIAPHRAGM))
    pa_occluded = _project_any(mediastinum | below, 2)
    masks = {
        "lung_mask_pa_any": _project_any(lung, 2),
        "lung_mask_lateral_any": _project_any(lung, 1),
        "lung_mask_pa_left": lung_field(_project_any(lung_left, 2), pa_occluded),
        "lung_mask_pa_right": lung_field(_project_any(lung_right, 2), pa_occluded),
    }
    masks["lung_mask_pa"] = masks["lung_mask_pa_left"] | masks["lung_mask_pa_right"]
    lateral_field = _project_any(lung, 1) & ~_project_any(below, 1)
    masks["lung_mask_lateral"] = ndimage.binary_fill_holes(_largest_component(lateral_field))
    hidden = lung & ~masks["lung_mask_pa"][:, :, None]
    hidden_fraction = float(hidden.sum()) / max(int(lung.sum()), 1)
    ribs = {}
    rib_lateral = {}
    for side in ("left", "right"):
        for number in range(1, NUMBER_OF_RIBS + 1):
            value = ct.rib_id(side, number)
            if value is None:
                continue
            rib = labels == value
            if rib.any():
                ribs[f"rib_{side}_{number}"] = _project_any(rib, 2)
                rib_lateral[f"rib_{side}_{number}"] = _project_any(rib, 1)
    return masks, ribs, rib_lateral, hidden_fraction


def rib_seed(mask: np.ndarray, others: np.ndarray, side: str) -> tuple[float, float] | None:
    """Where a careful user clicks inside a rib on the PA image: the thickest spot of
    the rib's lateral arc (the outer fifth of its width), away from other ribs."""
    own = mask & ~others
    if not own.any():
        return None
    cols = np.nonzero(own.any(axis=0))[0]
    lo, hi = cols.min(), cols.max()
    half = np.zeros_like(own)
    # left ribs are on the image's right: their outer half has the larger columns
    reach = max(2, (hi - lo) // 5)
    if side == "left":
        half[:, hi - reach:] = True
    else:
        half[:, : lo + reach + 1] = True
    candidates = own & half
    if not candidates.any():
        candidates = own
    depth = ndimage.distance_transform_edt(candidates)
    row, col = np.unravel_index(int(np.argmax(depth)), depth.shape)
    return float(row), float(col)


def border_point(mask: np.ndarray, posterior: bool) -> tuple[float, float] | None:
    """The rear-most (``posterior``) or front-most pixel of a rib on the lateral image."""
    cols = np.nonzero(mask.any(axis=0))[0]
    if cols.size == 0:
        return None
    col = cols.max() if posterior else cols.min()
    rows = np.nonzero(mask[:, col])[0]
    return float(rows.mean()), float(col)


def frame_labels(labels: np.ndarray, ct_spacing_mm, voxel_mm: float) -> np.ndarray:
    """Resample a CT-grid label array ``[i, j, k]`` to frame voxels of ``voxel_mm`` (nearest)."""
    shape = [max(1, int(round(n * s / voxel_mm))) for n, s in zip(labels.shape, ct_spacing_mm)]
    index = [np.clip(np.floor((np.arange(n) + 0.5) * voxel_mm / s).astype(int), 0, m - 1)
             for n, s, m in zip(shape, ct_spacing_mm, labels.shape)]
    return labels[np.ix_(*index)]


# --- the whole simulation ----------------------------------------------------------------

def simulate(ct: CTVolume, settings: SimulationSettings | None = None, progress=None) -> Simulation:
    """Simulate a PA and a lateral radiograph of ``ct`` with their ground truth."""
    settings = settings or SimulationSettings()
    report = progress or (lambda fraction, message: None)
    rng = np.random.default_rng(settings.seed)
    spacing = ct.spacing_mm
    report(0.05, "body mask")
    body = body_mask(ct.hu)
    centre = ndimage.center_of_mass(body.any(axis=0))
    hu, labels = remove_contrast_medium(ct.hu, ct.labels, ct), ct.labels
    if settings.rotation_deg:
        report(0.15, f"rotating the patient by {settings.rotation_deg:g} degrees")
        hu = rotate_about_vertical(np.where(body, hu, -1000.0), settings.rotation_deg, centre, spacing[1:], order=1)
        body = rotate_about_vertical(body.astype(np.uint8), settings.rotation_deg, centre, spacing[1:], 0) > 0
        labels = rotate_about_vertical(labels, settings.rotation_deg, centre, spacing[1:], order=0)
    report(0.3, "line integrals")
    mu = attenuation(hu, body, settings)
    pa_integral, lateral_integral = line_integrals(mu, spacing)
    del mu
    s = settings.spacing_mm
    pa_integral = to_detector(pa_integral, (spacing[0], spacing[1]), s)
    lateral_integral = to_detector(lateral_integral, (spacing[0], spacing[2]), s)
    reference = float(np.percentile(np.concatenate([pa_integral.ravel(), lateral_integral.ravel()]), 99.9))
    pa_pixels = display_radiograph(pa_integral, settings, reference, rng)
    lateral_pixels = display_radiograph(lateral_integral, settings, reference, rng)
    frame = ImageFrame(s, pa_pixels.shape, lateral_pixels.shape)
    source = "simulated from CT"
    pa = Radiograph(pa_pixels, (s, s), PA, source, ["simulated (DRR)"])
    lateral = Radiograph(lateral_pixels, (s, s), LATERAL, source, ["simulated (DRR)"])

    report(0.55, "projected ground truth")
    masks_ct, ribs_ct, ribs_lateral_ct, hidden_fraction = projected_truth(ct, labels)
    pa_grid, lateral_grid = (spacing[0], spacing[1]), (spacing[0], spacing[2])
    truth_masks = {
        name: _fit(resample_mask(mask, lateral_grid if "lateral" in name else pa_grid, s),
                   lateral_pixels.shape if "lateral" in name else pa_pixels.shape)
        for name, mask in masks_ct.items()
    }
    rib_masks = {name: _fit(resample_mask(mask, pa_grid, s), pa_pixels.shape) for name, mask in ribs_ct.items()}
    ribs_lateral = {name: _fit(resample_mask(m, lateral_grid, s), lateral_pixels.shape)
                    for name, m in ribs_lateral_ct.items()}

    report(0.75, "clicks of a careful user")
    rib_seeds = _rib_seeds(rib_masks)
    lateral_points = _lateral_points(ribs_lateral)
    if ribs_lateral:  # the bony rib cage on the lateral image, for the lateral-border benchmarks
        truth_masks["rib_cage_lateral"] = np.logical_or.reduce(list(ribs_lateral.values()))

    report(0.85, "3D truth in the image frame")
    v = settings.truth_voxel_mm
    lung3 = np.zeros(labels.shape, np.uint8)
    lung3[np.isin(labels, ct.ids_matching("lung_", "_left"))] = LUNG_LABELS_3D["lung_left"]
    lung3[np.isin(labels, ct.ids_matching("lung_", "_right"))] = LUNG_LABELS_3D["lung_right"]
    rib3 = np.zeros(labels.shape, np.uint8)
    for side, base in (("left", 0), ("right", NUMBER_OF_RIBS)):
        for number in range(1, NUMBER_OF_RIBS + 1):
            value = ct.rib_id(side, number)
            if value is not None:
                rib3[labels == value] = base + number
    lungs_3d = frame_labels(lung3, spacing, v)
    ribs_3d = frame_labels(rib3, spacing, v)

    meta = {
        "settings": asdict(settings),
        "frame": frame.to_dict(),
        "ct": {
            "spacing_mm_ijk": list(spacing),
            "shape_ijk": list(ct.hu.shape),
            "corner_ras_mm": list(ct.corner_ras),
            "ct_ras_to_frame_ras": "frame = R_z(rotation_deg about centre) * ct - corner_ras_mm",
            "rotation_centre_ras_mm": [ct.corner_ras[0] - (centre[0] + 0.5) * spacing[1],
                                       ct.corner_ras[1] - (centre[1] + 0.5) * spacing[2]],
        },
        "display": {"line_integral_at_full_scale": reference, "full_scale_value": 60000,
                    "formula": "value = 60000 * clip(L / L_full, 0, 1) ** gamma (+ noise)"},
        "labels_3d": {"lungs": LUNG_LABELS_3D,
                      "ribs": {f"rib_{side}_{n}": base + n for side, base in (("left", 0), ("right", 12))
                               for n in range(1, NUMBER_OF_RIBS + 1)},
                      "voxel_mm": v},
        "truth_definitions": {
            "lung_mask_pa_any": "any lung voxel on the PA ray",
            "lung_mask_pa": "lung on the ray and not overlapped by heart, great vessels (not the subclavian "
                            "arteries over the apices), trachea, oesophagus, spine or organs below the diaphragm; "
                            "per side the largest region, holes filled",
            "lung_mask_lateral_any": "any lung voxel on the lateral ray",
            "lung_mask_lateral": "lung on the ray and not overlapped by organs below the diaphragm; "
                                 "largest region, holes filled (the heart is overlapped by lung in this view)",
            "lateral_points": "P<n>: rear-most pixel of rib n (both sides) on the lateral image; A<n>: front-most "
                              f"pixel of rib n for ribs 1-{TRUE_RIBS_REACHING_FRONT}",
            "rib_cage_lateral": "all ribs projected on the lateral image (the bony rib cage seen from the side); "
                                "its outline is scalloped between ribs, so compare borders with care",
            "rib_seeds": "L<n>/R<n>: the thickest spot of the lateral arc (outer fifth) of rib n on the PA image",
        },
        "lung_fraction_hidden_on_pa": hidden_fraction,
        "ribs_present": sorted(rib_masks),
    }
    report(1.0, "done")
    return Simulation(pa, lateral, frame, truth_masks, rib_masks, lungs_3d, ribs_3d, lateral_points, rib_seeds, meta)


def _fit(mask: np.ndarray, shape) -> np.ndarray:
    """Crop or pad a resampled mask to exactly ``shape`` (rounding can differ by a pixel)."""
    out = np.zeros(shape, bool)
    rows, cols = min(shape[0], mask.shape[0]), min(shape[1], mask.shape[1])
    out[:rows, :cols] = mask[:rows, :cols]
    return out


def _rib_seeds(rib_masks: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    seeds = {}
    for name, mask in rib_masks.items():
        _, side, number = name.split("_")
        others = np.zeros_like(mask)
        for other_name, other in rib_masks.items():
            if other_name != name:
                others |= other
        point = rib_seed(mask, others, side)
        if point is not None:
            seeds[("L" if side == "left" else "R") + number] = point
    return dict(sorted(seeds.items(), key=lambda item: (item[0][0], int(item[0][1:]))))


def _lateral_points(ribs_lateral: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    points = {}
    for number in range(1, NUMBER_OF_RIBS + 1):
        union = None
        for side in ("left", "right"):
            mask = ribs_lateral.get(f"rib_{side}_{number}")
            if mask is not None:
                union = mask if union is None else union | mask
        if union is None:
            continue
        rear = border_point(union, posterior=True)
        if rear:
            points[f"P{number}"] = rear
        if number <= TRUE_RIBS_REACHING_FRONT:
            front = border_point(union, posterior=False)
            if front:
                points[f"A{number}"] = front
    return points


def write_simulation(simulation: Simulation, out_dir) -> list[str]:
    """Write the radiographs, ``meta.json`` and ``truth/`` as ``cli.md`` lists them; return the files."""
    import json
    from pathlib import Path

    from .frame_volume import write_frame_volume
    from .points import pixels_to_ras, write_markups_json, write_points_csv
    from .radiograph import save_mask_png, save_radiograph

    out = Path(out_dir)
    truth = out / "truth"
    (truth / "ribs").mkdir(parents=True, exist_ok=True)
    written = []

    def done(path):
        written.append(str(path.relative_to(out)))

    for name, radiograph in (("pa", simulation.pa), ("lateral", simulation.lateral)):
        for suffix in (".png", ".nrrd"):
            save_radiograph(out / f"{name}{suffix}", radiograph)
            done(out / f"{name}{suffix}")
    for name, mask in simulation.truth_masks.items():
        save_mask_png(truth / f"{name}.png", mask)
        done(truth / f"{name}.png")
    for name, mask in simulation.rib_masks.items():
        save_mask_png(truth / "ribs" / f"{name}.png", mask)
        done(truth / "ribs" / f"{name}.png")
    v = simulation.meta["labels_3d"]["voxel_mm"]
    for name, volume in (("lungs", simulation.lungs_3d), ("ribs", simulation.ribs_3d)):
        write_frame_volume(truth / f"{name}.nrrd", volume, v)
        done(truth / f"{name}.nrrd")
    frame = simulation.frame
    for name, points, view in (("lateral_points", simulation.lateral_points, LATERAL),
                               ("rib_seeds", simulation.rib_seeds, PA)):
        write_markups_json(truth / f"{name}.mrk.json", pixels_to_ras(points, frame, view), name=name)
        write_points_csv(truth / f"{name}.csv", points)
        done(truth / f"{name}.mrk.json")
        done(truth / f"{name}.csv")
    meta = dict(simulation.meta)
    meta["files"] = sorted(written) + ["meta.json"]
    meta["lateral_points_px"] = {k: list(v) for k, v in simulation.lateral_points.items()}
    meta["rib_seeds_px"] = {k: list(v) for k, v in simulation.rib_seeds.items()}
    with open(out / "meta.json", "w") as handle:
        json.dump(meta, handle, indent=2)
    return meta["files"]
