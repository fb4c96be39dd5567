"""Synthetic patients: neck trees (aortic arch to intracranial ICA) and body trees (femorals to the
descending aorta) drawn from a seed, fused into one patient as in the paper.

``synth_neck(seed)`` draws a :class:`NeckParams` from ``np.random.default_rng(seed)`` and builds
the tree; ``synth_body(seed)`` does the same with :class:`BodyParams`; ``synth_patient(seed)``
fuses a neck with the shared body (the paper used one body CTA for all 40 patients). Keyword
overrides force any parameter (``synth_neck(3, arch_type="III", bovine=True)``); every parameter
takes one uniform variate from the seed in a fixed order, so forcing one leaves all the others
as they were, except those drawn relative to it (the elevation ratio, arch height and apex
position follow the arch type; ascending and descending radii follow the arch radius).

Coordinates are LPS millimetres (+x patient left, +y posterior, +z superior). The neck's origin
is at the top of the aortic-arch centerline (z = 0) on the patient's midline. Trees follow the
package conventions: the neck is rooted at the lower end of its descending aorta and its aortic
chain runs ``aorta_descending`` (to the LSA origin, the "top of the descending aorta") ->
``aorta_arch_<k>`` (between take-offs) -> ``aorta_ascending`` (to the aortic root, a leaf); the
body is rooted at the right common femoral artery (the insertion) and runs RFA -> REIA -> RCIA ->
``aorta_abdominal`` -> ``aorta_thoracic`` (a leaf ending at the top of its descending aorta).

Centerlines are centripetal Catmull-Rom curves through anatomical waypoints (coils, kinks and
S-bends of the ICA are analytic shapes sampled into those waypoints), resampled every
:data:`POINT_SPACING_MM`; radii are monotone cubic (PCHIP) tapers through anatomical anchors.

Sources for the numbers (ranges, not exact reproductions of any one table):

- Arch types by arch elevation, the vertical distance from the top of the arch to the BCT origin
  in LCCA diameters: type I < 1, II 1-2, III > 2. Madhwal S et al., "Predictors of difficult
  carotid stenting as determined by aortic arch angiography", J Invasive Cardiol 2008;20:200-4
  (the angiographic form of Myla's type I/II/III classification). Type III arches are longer and
  taller; types II-III are more frequent with age, so a stroke population is drawn about half
  type I, 30% II, 20% III.
- Arch geometry: width (ascending-descending centerline distance) 65-90 mm and height 28-50 mm in
  middle-aged to elderly adults, Redheuil A et al., "Age-related changes in aortic arch geometry",
  J Am Coll Cardiol 2011;58:1262-70. The arch plane faces left-anterior: an LAO 40-55 degree view
  opens it, so the plane is turned 35-50 degrees from the sagittal plane.
- Aortic lumen radii (diameter / 2): ascending 14-18 mm, arch 12-15 mm, descending 11-14 mm, and
  abdominal 7-11 mm, tapering to the bifurcation. Hager A et al., "Diameters of the thoracic aorta
  throughout life as measured with helical CT", Z Kardiol 2002;91:674-82; Johnston KW et al.,
  "Suggested standards for reporting on arterial aneurysms", J Vasc Surg 1991;13:452-8.
- Bovine arch (BCT and LCCA from one origin), 13-27% of people: Layton KF et al., "Bovine aortic
  arch variant in humans: clarification of a common misnomer", AJNR 2006;27:1541-2. Drawn at 20%.
- Left vertebral from the arch between LCCA and LSA, about 3-6%: Natsis KI et al., "Anatomical
  variations in the branches of the human aortic arch in 633 angiographies", Surg Radiol Anat
  2009;31:319-23; Lazaridis N et al., Surg Radiol Anat 2018;40:1273-80. Drawn at 5%.
- Supra-aortic trunks: BCT 35-50 mm long, radius 5-7 mm; subclavians radius 3.8-5 mm; Gray's
  Anatomy (41st ed.), ch. 56-57. Carotid bifurcation at C3-C4, about 110-135 mm above the arch
  top, right CCA ~ 80-110 mm, left CCA ~ 20 mm longer. CCA radius 3.0-4.0 mm, ICA 2.1-2.9 mm,
  ECA 1.6-2.3 mm, with a carotid bulb ~1.25x the ICA: Krejza J et al., "Carotid artery diameter
  in men and women and the relation to body and neck size", Stroke 2006;37:1103-5; Williams MA,
  Nicolaides AN, Eur J Vasc Surg 1987;1:91-6. Vertebral radius 1.3-2.2 mm, entering the C6
  transverse foramen (Jeng JS, Yip PK, Ultrasound Med Biol 2004;30:605-9).
- ICA tortuosity (Weibel J, Fields WS, "Tortuosity, coiling, and kinking of the internal carotid
  artery", Neurology 1965;15:7-18): *tortuous* (S/C elongation), *coil* (a 360-degree loop),
  *kink* (an acute angulation; Metz grades, interior angle 90 down to 30 degrees: Metz H et al.,
  Lancet 1961;1:424-6). Found in 10-40% of angiograms and more often in stroke patients
  (Togay-Isikay C et al., "Carotid artery tortuosity, kinking, coiling: stroke risk factor,
  marker, or curiosity?", Acta Neurol Belg 2005;105:68-72): drawn per ICA 60% straight,
  20% tortuous, 10% coil, 10% kink, 15-25 mm above the bifurcation (where they usually sit).
- Body: descending thoracic aorta from the mid-thorax to the hiatus at T12, abdominal aorta
  110-145 mm to the bifurcation at L4, common iliacs 40-60 mm at 18-32 degrees from the midline
  (a 40-65 degree aortic bifurcation), internal iliacs radius 2.5-3.5 mm, external iliacs radius
  3.3-4.3 mm over the pelvic brim to the inguinal ligament, common femorals radius 3.2-4.2 mm
  (Sandgren T et al., "The diameter of the common femoral artery in healthy human", J Vasc Surg
  1999;29:503-10); Gray's Anatomy, ch. 61, 76, 80.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree

from .fusion import FusionReport, fuse
from .tree import CoordinateFrame, Label, VesselTree

POINT_SPACING_MM = 1.5  # output centerline sampling
_DENSE_MM = 0.25  # internal sampling of the curves before resampling
SHARED_BODY_SEED = 0  # the one body every synth_patient shares by default (as in the paper)

LEFT = np.array([1.0, 0.0, 0.0])  # LPS axes
RIGHT = -LEFT
POSTERIOR = np.array([0.0, 1.0, 0.0])
ANTERIOR = -POSTERIOR
SUPERIOR = np.array([0.0, 0.0, 1.0])
INFERIOR = -SUPERIOR

ARCH_TYPES = ("I", "II", "III")
ARCH_TYPE_WEIGHTS = (0.5, 0.3, 0.2)
# arch elevation (top of arch to BCT origin) in LCCA diameters (Madhwal 2008), with margins
ARCH_ELEVATION_RANGE = {"I": (0.25, 0.95), "II": (1.05, 1.95), "III": (2.05, 3.0)}
ARCH_HEIGHT_RANGE_MM = {"I": (28.0, 38.0), "II": (32.0, 44.0), "III": (38.0, 50.0)}
ARCH_APEX_FRACTION_RANGE = {"I": (0.45, 0.6), "II": (0.5, 0.65), "III": (0.55, 0.7)}
BOVINE_PREVALENCE = 0.20  # Layton 2006: 13-27%
LVA_FROM_ARCH_PREVALENCE = 0.05  # Natsis 2009, Lazaridis 2018: ~3-6%
TORTUOSITY_KINDS = ("straight", "tortuous", "coil", "kink")
TORTUOSITY_WEIGHTS = (0.6, 0.2, 0.1, 0.1)  # Weibel & Fields 1965; Togay-Isikay 2005


# ====================================================================== parameters
def _uniform(lo: float, hi: float):
    return lambda u, v: float(lo + (hi - lo) * u)


def _choice(options: tuple[str, ...], weights: tuple[float, ...]):
    cum = np.cumsum(weights) / np.sum(weights)
    return lambda u, v: options[int(np.searchsorted(cum, u, side="right"))]


def _bernoulli(p: float):
    return lambda u, v: bool(u < p)


def _arch_type_of(ratio: float) -> str:
    return "I" if ratio < 1.0 else ("II" if ratio <= 2.0 else "III")


def _draw(cls, samplers: dict, rng: np.random.Generator, overrides: dict, who: str):
    """One uniform per field in declaration order; overrides replace a field's draw."""
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise TypeError(f"{who}() got unknown parameter(s) {unknown}; {cls.__name__} has {names}")
    u = rng.random(len(names))
    vals: dict[str, object] = {}
    for k, nm in enumerate(names):
        vals[nm] = overrides[nm] if nm in overrides else samplers[nm](float(u[k]), vals)
    return cls(**vals)


@dataclass(frozen=True)
class NeckParams:
    """Everything that shapes a synthetic neck tree (mm, degrees). Ranges: the module docstring.

    The arch is a curve in a vertical plane turned ``arch_yaw_deg`` from the sagittal plane:
    a straight ascending leg from the aortic root, a quarter ellipse up to the apex (the top of
    the arch, z = 0), a quarter ellipse down to the descending leg, which runs down to the neck's
    lower end (the root). ``arch_width_mm`` is the ascending-descending distance at the foot of
    the ellipses, ``arch_height_mm`` the apex above it.
    """

    arch_type: str  # "I", "II", "III" (Madhwal 2008)
    arch_elevation_ratio: float  # top of arch to BCT origin, in LCCA diameters; fits arch_type
    bovine: bool  # BCT and LCCA share one origin (Layton 2006)
    lva_from_arch: bool  # left vertebral straight off the arch (Natsis 2009)
    arch_width_mm: float  # 65-90 (Redheuil 2011)
    arch_height_mm: float  # by arch type within 28-50 (Redheuil 2011; type III arches are taller)
    arch_apex_fraction: float  # apex position across the width: by type, I 0.45-0.6, II
    # 0.5-0.65, III 0.55-0.7 (elongated type III arches rise long before their top)
    lsa_to_descending_mm: float  # LSA origin to the descending leg across the arch, 20-32
    arch_yaw_deg: float  # arch plane from the sagittal plane, 35-50 (LAO 40-55 opens it)
    lsa_origin_x_mm: float  # the LSA leaves the arch left of the trachea: 8-16 mm left of midline
    ascending_below_mm: float  # aortic root below the foot of the arch ellipse, 20-35
    ascending_lean_mm: float  # aortic root displaced towards the descending side, 4-12
    descending_below_mm: float  # neck root below the foot of the ellipse, 15-35
    aorta_arch_radius_mm: float  # transverse arch, 12-15 (Hager 2002)
    aorta_ascending_radius_mm: float  # arch + 1..3
    aorta_descending_radius_mm: float  # at the LSA origin, arch - 0.5..2
    origin_gap_mm: float  # spacing of neighbouring take-offs beyond their radii, 4-10
    bct_length_mm: float  # 35-50 (Gray's)
    bct_radius_mm: float  # 5-7
    bct_bifurcation_lateral_mm: float  # BCT bifurcation right of the midline, 20-30 (behind SCJ)
    rsa_radius_mm: float  # 3.8-5
    lsa_radius_mm: float  # 3.8-5
    rsa_length_mm: float  # lateral reach of the subclavian to the first rib, 55-75
    lsa_length_mm: float  # 65-85 (the LSA rises out of the chest first)
    rcca_radius_mm: float  # 3.0-4.0 (Krejza 2006)
    lcca_radius_mm: float  # 3.0-4.0; its diameter is the arch-type yardstick
    carotid_bifurcation_height_mm: float  # right bifurcation above the arch top, 110-135 (C3-C4)
    left_bifurcation_offset_mm: float  # left minus right bifurcation height, -10..10
    rcca_lateral_mm: float  # bifurcation distance from the midline, 25-33
    lcca_lateral_mm: float
    carotid_bifurcation_y_mm: float  # antero-posterior position of the bifurcations, -8..2
    rica_radius_mm: float  # 2.1-2.9 (Krejza 2006)
    lica_radius_mm: float
    reca_radius_mm: float  # 1.6-2.3
    leca_radius_mm: float
    eca_length_mm: float  # height the ECA trunk reaches above the bifurcation, 50-70
    ica_cervical_height_mm: float  # bifurcation to skull base (carotid canal), 62-78
    rica_tortuosity: str  # "straight", "tortuous", "coil", "kink" (Weibel & Fields 1965)
    lica_tortuosity: str
    rica_tortuosity_height_mm: float  # feature start above the bifurcation, 15-25
    lica_tortuosity_height_mm: float
    rica_tortuosity_size: float  # 0..1: S amplitude 5-12 mm, coil radius 5-9 mm, kink 90-30 deg
    lica_tortuosity_size: float
    rica_tortuosity_direction_deg: float  # bulge from lateral (0) towards posterior (90), -15..50
    # (away from the ECA in front and the vertebral behind)
    lica_tortuosity_direction_deg: float
    rva_radius_mm: float  # 1.3-2.2 (Jeng & Yip 2004)
    lva_radius_mm: float
    rva_origin_mm: float  # along the RSA from its origin, 10-20
    lva_origin_mm: float  # along the LSA from its origin, 22-32 (past its rise out of the chest)
    vertebral_entry_depth_mm: float  # C6 transverse foramen below the carotid bifurcation, 20-35

    @classmethod
    def draw(cls, rng: np.random.Generator, **overrides) -> NeckParams:
        """Draw every field from ``rng`` (literature ranges); ``overrides`` force fields."""
        ov = dict(overrides)
        if "arch_elevation_ratio" in ov:
            t = _arch_type_of(float(ov["arch_elevation_ratio"]))
            if ov.setdefault("arch_type", t) != t:
                raise ValueError(f"arch_elevation_ratio={ov['arch_elevation_ratio']} makes a type "
                                 f"{t} arch, not type {ov['arch_type']} (Madhwal 2008: I < 1, "
                                 "II 1-2, III > 2 LCCA diameters)")
        if "arch_type" in ov and ov["arch_type"] not in ARCH_TYPES:
            raise ValueError(f"arch_type must be one of {ARCH_TYPES}, got {ov['arch_type']!r}")
        for side in ("rica", "lica"):
            kind = ov.get(f"{side}_tortuosity")
            if kind is not None and kind not in TORTUOSITY_KINDS:
                raise ValueError(f"{side}_tortuosity must be one of {TORTUOSITY_KINDS}, "
                                 f"got {kind!r}")

        def by_type(table):
            return lambda u, v: float(table[v["arch_type"]][0]
                                      + (table[v["arch_type"]][1] - table[v["arch_type"]][0]) * u)

        s = {
            "arch_type": _choice(ARCH_TYPES, ARCH_TYPE_WEIGHTS),
            "arch_elevation_ratio": by_type(ARCH_ELEVATION_RANGE),
            "bovine": _bernoulli(BOVINE_PREVALENCE),
            "lva_from_arch": _bernoulli(LVA_FROM_ARCH_PREVALENCE),
            "arch_width_mm": _uniform(65, 90),
            "arch_height_mm": by_type(ARCH_HEIGHT_RANGE_MM),
            "arch_apex_fraction": by_type(ARCH_APEX_FRACTION_RANGE),
            "lsa_to_descending_mm": _uniform(20, 32),
            "arch_yaw_deg": _uniform(35, 50),
            "lsa_origin_x_mm": _uniform(8, 16),
            "ascending_below_mm": _uniform(20, 35),
            "ascending_lean_mm": _uniform(4, 12),
            "descending_below_mm": _uniform(15, 35),
            "aorta_arch_radius_mm": _uniform(12, 15),
            "aorta_ascending_radius_mm": lambda u, v: v["aorta_arch_radius_mm"] + 1 + 2 * u,
            "aorta_descending_radius_mm": lambda u, v: v["aorta_arch_radius_mm"] - 0.5 - 1.5 * u,
            "origin_gap_mm": _uniform(4, 10),
            "bct_length_mm": _uniform(35, 50),
            "bct_radius_mm": _uniform(5.0, 7.0),
            "bct_bifurcation_lateral_mm": _uniform(20, 30),
            "rsa_radius_mm": _uniform(3.8, 5.0),
            "lsa_radius_mm": _uniform(3.8, 5.0),
            "rsa_length_mm": _uniform(55, 75),
            "lsa_length_mm": _uniform(65, 85),
            "rcca_radius_mm": _uniform(3.0, 4.0),
            "lcca_radius_mm": _uniform(3.0, 4.0),
            "carotid_bifurcation_height_mm": _uniform(110, 135),
            "left_bifurcation_offset_mm": _uniform(-10, 10),
            "rcca_lateral_mm": _uniform(25, 33),
            "lcca_lateral_mm": _uniform(25, 33),
            "carotid_bifurcation_y_mm": _uniform(-8, 2),
            "rica_radius_mm": _uniform(2.1, 2.9),
            "lica_radius_mm": _uniform(2.1, 2.9),
            "reca_radius_mm": _uniform(1.6, 2.3),
            "leca_radius_mm": _uniform(1.6, 2.3),
            "eca_length_mm": _uniform(50, 70),
            "ica_cervical_height_mm": _uniform(62, 78),
            "rica_tortuosity": _choice(TORTUOSITY_KINDS, TORTUOSITY_WEIGHTS),
            "lica_tortuosity": _choice(TORTUOSITY_KINDS, TORTUOSITY_WEIGHTS),
            "rica_tortuosity_height_mm": _uniform(15, 25),
            "lica_tortuosity_height_mm": _uniform(15, 25),
            "rica_tortuosity_size": _uniform(0, 1),
            "lica_tortuosity_size": _uniform(0, 1),
            "rica_tortuosity_direction_deg": _uniform(-15, 50),
            "lica_tortuosity_direction_deg": _uniform(-15, 50),
            "rva_radius_mm": _uniform(1.3, 2.2),
            "lva_radius_mm": _uniform(1.3, 2.2),
            "rva_origin_mm": _uniform(10, 20),
            "lva_origin_mm": _uniform(22, 32),
            "vertebral_entry_depth_mm": _uniform(20, 35),
        }
        p = _draw(cls, s, rng, ov, "synth_neck")
        if p.arch_type not in ARCH_TYPES:
            raise ValueError(f"arch_type must be one of {ARCH_TYPES}, got {p.arch_type!r}")
        elevation = p.arch_elevation_ratio * 2 * p.lcca_radius_mm
        if elevation > p.arch_height_mm - 4:
            raise ValueError(f"arch elevation {elevation:.1f} mm (ratio {p.arch_elevation_ratio} x "
                             f"LCCA diameter) does not fit an arch {p.arch_height_mm:.1f} mm high")
        return p


@dataclass(frozen=True)
class BodyParams:
    """Everything that shapes a synthetic body tree (mm, degrees). Ranges: module docstring.

    Body coordinates: LPS, the top of the descending aorta at z = 0, x = 0 on the midline.
    """

    thoracic_length_mm: float  # top of the descending aorta to the hiatus (T12), 100-140
    abdominal_length_mm: float  # hiatus to the aortic bifurcation (L4), 110-145
    aorta_top_radius_mm: float  # 11-12.5 (Hager 2002), the middle of the necks' range
    aorta_hiatus_radius_mm: float  # top x 0.85-0.95
    aorta_bifurcation_radius_mm: float  # 7-9 (Johnston 1991: infrarenal ~ 15-18 mm diameter)
    top_x_mm: float  # descending aorta left of the spine, 22-30
    top_y_mm: float  # 18-28
    hiatus_x_mm: float  # the aorta drifts to the midline by T12, 2-8
    thoracic_sway_mm: float  # lateral bow of the elderly descending aorta, -6..6
    lordosis_mm: float  # aortic bifurcation anterior of the hiatus, 15-30
    aortic_bifurcation_x_mm: float  # 0-8 (slightly left)
    rcia_length_mm: float  # 40-60 (Gray's)
    lcia_length_mm: float
    rcia_angle_deg: float  # from the vertical, 18-32 each (40-65 degree bifurcation)
    lcia_angle_deg: float
    rcia_radius_mm: float  # 4.0-5.5
    lcia_radius_mm: float
    iia_radius_mm: float  # 2.5-3.5
    iia_length_mm: float  # 30-45
    eia_lateral_mm: float  # iliac bifurcation to the inguinal ligament: lateral 40-55
    eia_drop_mm: float  # downwards 65-85
    eia_anterior_mm: float  # forwards 35-50 (over the pelvic brim)
    reia_radius_mm: float  # 3.3-4.3
    leia_radius_mm: float
    cfa_length_mm: float  # inguinal ligament to the access site, 35-50
    rfa_radius_mm: float  # 3.2-4.2 (Sandgren 1999)
    lfa_radius_mm: float

    @classmethod
    def draw(cls, rng: np.random.Generator, **overrides) -> BodyParams:
        """Draw every field from ``rng`` (literature ranges); ``overrides`` force fields."""
        s = {
            "thoracic_length_mm": _uniform(100, 140),
            "abdominal_length_mm": _uniform(110, 145),
            "aorta_top_radius_mm": _uniform(11.0, 12.5),
            "aorta_hiatus_radius_mm": lambda u, v: v["aorta_top_radius_mm"] * (0.85 + 0.1 * u),
            "aorta_bifurcation_radius_mm": _uniform(7.0, 9.0),
            "top_x_mm": _uniform(22, 30),
            "top_y_mm": _uniform(18, 28),
            "hiatus_x_mm": _uniform(2, 8),
            "thoracic_sway_mm": _uniform(-6, 6),
            "lordosis_mm": _uniform(15, 30),
            "aortic_bifurcation_x_mm": _uniform(0, 8),
            "rcia_length_mm": _uniform(40, 60),
            "lcia_length_mm": _uniform(40, 60),
            "rcia_angle_deg": _uniform(18, 32),
            "lcia_angle_deg": _uniform(18, 32),
            "rcia_radius_mm": _uniform(4.0, 5.5),
            "lcia_radius_mm": _uniform(4.0, 5.5),
            "iia_radius_mm": _uniform(2.5, 3.5),
            "iia_length_mm": _uniform(30, 45),
            "eia_lateral_mm": _uniform(40, 55),
            "eia_drop_mm": _uniform(65, 85),
            "eia_anterior_mm": _uniform(35, 50),
            "reia_radius_mm": _uniform(3.3, 4.3),
            "leia_radius_mm": _uniform(3.3, 4.3),
            "cfa_length_mm": _uniform(35, 50),
            "rfa_radius_mm": _uniform(3.2, 4.2),
            "lfa_radius_mm": _uniform(3.2, 4.2),
        }
        return _draw(cls, s, rng, dict(overrides), "synth_body")


# ====================================================================== curves
def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _catmull_rom(waypoints, start_tangent=None, end_tangent=None, step=_DENSE_MM) -> np.ndarray:
    """Centripetal Catmull-Rom curve through ``waypoints`` (no cusps or self-loops per segment).

    End tangents, when given, set the phantom points beyond the ends.
    """
    p = np.asarray(waypoints, dtype=float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6])
    p = p[keep]
    d_first = np.linalg.norm(p[1] - p[0])
    d_last = np.linalg.norm(p[-1] - p[-2])
    first = p[0] - (p[1] - p[0]) if start_tangent is None else \
        p[0] - _unit(np.asarray(start_tangent, float)) * d_first
    last = p[-1] + (p[-1] - p[-2]) if end_tangent is None else \
        p[-1] + _unit(np.asarray(end_tangent, float)) * d_last
    q = np.vstack([first, p, last])
    out = [p[:1]]
    for i in range(1, len(q) - 2):
        p0, p1, p2, p3 = q[i - 1], q[i], q[i + 1], q[i + 2]
        t0 = 0.0
        t1 = t0 + np.linalg.norm(p1 - p0) ** 0.5
        t2 = t1 + np.linalg.norm(p2 - p1) ** 0.5
        t3 = t2 + np.linalg.norm(p3 - p2) ** 0.5
        n = max(2, math.ceil(np.linalg.norm(p2 - p1) / step))
        t = np.linspace(t1, t2, n + 1)[1:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        c = (t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2
        c[-1] = p2
        out.append(c)
    return np.vstack(out)


def _filleted(corners, radius: float, step: float = 1.0) -> np.ndarray:
    """A polyline with each inner corner rounded by a circular arc of ``radius`` (mm)."""
    c = np.asarray(corners, dtype=float)
    out = [c[:1]]
    for i in range(1, len(c) - 1):
        a, b = _unit(c[i - 1] - c[i]), _unit(c[i + 1] - c[i])
        turn = math.pi - math.acos(float(np.clip(a @ b, -1, 1)))
        if turn < 1e-6:
            out.append(c[i:i + 1])
            continue
        f = min(radius * math.tan(turn / 2), 0.5 * np.linalg.norm(c[i] - c[i - 1]),
                0.5 * np.linalg.norm(c[i + 1] - c[i]))
        r = f / math.tan(turn / 2)
        p_in, p_out = c[i] + a * f, c[i] + b * f
        centre = c[i] + _unit(a + b) * (r / math.cos(turn / 2))
        u, w = p_in - centre, p_out - centre
        n = max(2, math.ceil(r * turn / step))
        ang = np.linspace(0, 1, n + 1)[:, None]
        arc = np.sin((1 - ang) * turn) / math.sin(turn) * u + np.sin(ang * turn) / \
            math.sin(turn) * w
        out.append(centre + arc)
    out.append(c[-1:])
    return np.vstack(out)


class _Path:
    """A dense centerline with arc length, cut and resampled into branches."""

    def __init__(self, dense: np.ndarray):
        self.pts = np.asarray(dense, dtype=float)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.pts, axis=0),
                                                                 axis=1))])
        self.length = float(self.s[-1])

    def at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self.length))
        return np.array([np.interp(s, self.s, self.pts[:, k]) for k in range(3)])

    def tangent(self, s: float, half: float = 1.0) -> np.ndarray:
        return _unit(self.at(s + half) - self.at(s - half))

    def nearest_s(self, point: np.ndarray) -> float:
        return float(self.s[int(np.argmin(np.linalg.norm(self.pts - point, axis=1)))])

    def piece(self, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
        """Points every ~POINT_SPACING_MM from arc ``a`` to ``b`` and their arc lengths."""
        n = max(2, int(round((b - a) / POINT_SPACING_MM)) + 1)
        s = np.linspace(a, b, n)
        pts = np.stack([np.interp(s, self.s, self.pts[:, k]) for k in range(3)], axis=1)
        return pts, s


def _taper(anchors, length: float):
    """Radius as a function of arc length: PCHIP through ``(arc_mm, radius)`` anchors.

    Negative arcs count from the end; the radius is constant beyond the first and last anchor.
    """
    xs, rs = [], []
    for a, r in anchors:
        x = float(np.clip(a if a >= 0 else length + a, 0.0, length))
        if xs and x <= xs[-1] + 1e-6:
            x = xs[-1] + 1e-3
        xs.append(x)
        rs.append(float(r))
    if len(xs) == 1:
        return lambda s: np.full(np.shape(s), rs[0])
    f = PchipInterpolator(xs, rs)
    return lambda s: f(np.clip(s, xs[0], xs[-1]))


def _vessel(waypoints, anchors, start_tangent=None, end_tangent=None):
    """Points and radii of one branch through ``waypoints``."""
    path = _Path(_catmull_rom(waypoints, start_tangent, end_tangent))
    pts, s = path.piece(0.0, path.length)
    return pts, _taper(anchors, path.length)(s)


# ====================================================================== ICA tortuosity
def _ica_feature(kind: str, base: np.ndarray, axis: np.ndarray, bulge: np.ndarray,
                 size: float, radius: float, away: np.ndarray) -> tuple[np.ndarray, float]:
    """Waypoints of one Weibel-Fields shape starting at ``base``, and the axial span it uses.

    ``axis`` is the local course of the cervical ICA, ``bulge`` the unit direction (normal to
    it) the shape leans to; a coil's pitch goes towards ``away`` (from the ECA).
    """
    t, n = axis, bulge
    b = np.cross(t, n)
    b = b if b @ away >= 0 else -b
    if kind == "tortuous":  # S-shaped elongation, amplitude 5-12 mm
        amp = 5.0 + 7.0 * size
        local = [(0, 0), (10, amp), (22, -0.8 * amp), (34, 0)]
        return np.array([base + a * t + o * n for a, o in local]), 34.0
    if kind == "coil":  # one full loop (radius 5-9 mm), pitched so the lumen clears itself
        loop_r = 5.0 + 4.0 * size
        pitch = 2 * radius + 3.0
        n_pts = max(16, math.ceil(2 * math.pi * loop_r / 1.5))
        psi = np.linspace(0, 2 * math.pi, n_pts + 1)[:, None]
        loop = base + loop_r * np.sin(psi) * t + loop_r * (1 - np.cos(psi)) * n \
            + pitch * psi / (2 * math.pi) * b
        lead_in = base - 8.0 * t
        lead_out = base + 8.0 * t + pitch * b
        return np.vstack([lead_in, loop[1:-1], loop[-1], lead_out]), 8.0 + loop_r
    if kind == "kink":  # acute angulation, interior angle 90 (size 0) to 30 (size 1) degrees
        interior = math.radians(90.0 - 60.0 * size)
        tilt = (math.pi - interior) / 2  # each limb's angle from the axis
        bend = 1.3 * radius  # centerline bend radius at the fold, about the lumen's own
        f_entry, f_apex = bend * math.tan(tilt / 2), bend * math.tan(tilt)
        limb = f_entry + f_apex + 3.0
        e1 = math.cos(tilt) * t + math.sin(tilt) * n
        e2 = math.cos(tilt) * t - math.sin(tilt) * n
        apex = base + limb * e1
        foot = apex + limb * e2
        corners = [base - 10.0 * t, base, apex, foot, foot + 10.0 * t]
        return _filleted(corners, bend, step=1.0), float((foot - base) @ t) + 10.0
    return np.empty((0, 3)), 0.0


# ====================================================================== neck
def _aortic_uv(p: NeckParams, apex_fraction: float) -> np.ndarray:
    """The aortic centerline in the arch plane (u across, v up; v = 0 at the ellipses' foot),
    from the neck's lower end up the descending aorta, over the arch, down to the aortic root."""
    w, h = p.arch_width_mm, p.arch_height_mm
    a = w * apex_fraction

    def bezier(p0, p1, p2, n):
        t = np.linspace(0, 1, n)[:, None]
        return (1 - t) ** 2 * np.array(p0) + 2 * (1 - t) * t * np.array(p1) + t ** 2 * np.array(p2)

    def quarter(cu, ru, theta0, theta1, n):
        th = np.linspace(theta0, theta1, n)
        return np.stack([cu + ru * np.cos(th), h * np.sin(th)], axis=1)

    dn = p.descending_below_mm
    desc_leg = bezier((w, -dn), (w, -dn / 2), (w, 0.0), 200)
    desc_arc = quarter(a, w - a, 0.0, math.pi / 2, 600)
    asc_arc = quarter(a, a, math.pi / 2, math.pi, 600)
    an, lean = p.ascending_below_mm, p.ascending_lean_mm
    asc_leg = bezier((0.0, 0.0), (0.0, -an / 2), (lean, -an), 200)
    return np.vstack([desc_leg, desc_arc[1:], asc_arc[1:], asc_leg[1:]])


@dataclass
class _Arch:
    uv: np.ndarray  # (k, 2) arch-plane coordinates of the dense centerline
    path: _Path  # the same in mm, before the left-right placement
    s_bct: float
    s_lcca: float
    s_lva: float | None
    s_lsa: float


def _arch(p: NeckParams, e_u: np.ndarray, origin: np.ndarray) -> _Arch:
    """The arch and where the vessels leave it: the BCT where the arch is ``elevation`` below its
    top (on the ascending side), the LCCA (and an arch LVA) next to it towards the descending
    aorta, each its radii plus a gap apart, and the LSA ``lsa_to_descending_mm`` before the
    descending leg, or further if the others leave no room."""
    uv = _aortic_uv(p, p.arch_apex_fraction)
    aorta = _Path(origin + uv[:, :1] * e_u + uv[:, 1:] * SUPERIOR)
    apex_i = int(np.argmax(aorta.pts[:, 2]))
    z_bct = float(aorta.pts[apex_i, 2]) - p.arch_elevation_ratio * 2 * p.lcca_radius_mm
    j = apex_i + int(np.argmax(aorta.pts[apex_i:, 2] <= z_bct))
    z0, z1 = aorta.pts[j - 1, 2], aorta.pts[j, 2]
    s_bct = float(aorta.s[j - 1] + (aorta.s[j] - aorta.s[j - 1]) * (z0 - z_bct) / (z0 - z1))
    gap = p.origin_gap_mm
    s_lcca = s_bct if p.bovine else s_bct - (p.bct_radius_mm + p.lcca_radius_mm + gap)
    prev_s, prev_r = s_lcca, (p.bct_radius_mm if p.bovine else p.lcca_radius_mm)
    s_lva = None
    if p.lva_from_arch:
        s_lva = prev_s - (prev_r + p.lva_radius_mm + gap)
        prev_s, prev_r = s_lva, p.lva_radius_mm
    u_lsa = p.arch_width_mm - p.lsa_to_descending_mm
    k = int(np.argmax(uv[: apex_i + 1, 0] <= u_lsa)) if uv[apex_i, 0] <= u_lsa else apex_i
    s_lsa = min(float(aorta.s[k]), prev_s - (prev_r + p.lsa_radius_mm + gap))
    return _Arch(uv, aorta, s_bct, s_lcca, s_lva, s_lsa)


def _neck_records(p: NeckParams) -> tuple[list, dict]:
    """Records for ``from_rooted_polylines`` and measured anatomy for the metadata."""
    yaw = math.radians(p.arch_yaw_deg)
    e_u = np.array([math.sin(yaw), math.cos(yaw), 0.0])  # across the arch: left-posterior
    w, h = p.arch_width_mm, p.arch_height_mm
    origin = np.array([-w / 2 * math.sin(yaw), -w / 2 * math.cos(yaw), -h])
    arch = _arch(p, e_u, origin)
    aorta, s_bct, s_lcca, s_lva, s_lsa = (arch.path, arch.s_bct, arch.s_lcca, arch.s_lva,
                                          arch.s_lsa)
    if s_lsa < 10.0:
        raise ValueError(f"the arch is too short for its take-offs (LSA origin {s_lsa:.1f} mm "
                         "from the neck root); raise descending_below_mm or arch_width_mm")
    # place the arch left-right so that the LSA leaves it where it should
    shift = (p.lsa_origin_x_mm - aorta.at(s_lsa)[0]) * LEFT
    aorta = _Path(aorta.pts + shift)
    arch_centre = origin + shift + w * p.arch_apex_fraction * e_u
    z_top = float(aorta.pts[:, 2].max())

    r_asc, r_arch, r_desc = (p.aorta_ascending_radius_mm, p.aorta_arch_radius_mm,
                             p.aorta_descending_radius_mm)
    k = min(15.0, (aorta.length - s_bct) / 2)
    r_aorta = _taper([(0.0, 0.96 * r_desc), (s_lsa, r_desc), ((s_lsa + s_bct) / 2, r_arch),
                      (s_bct, 0.5 * (r_arch + r_asc)), (s_bct + k, r_asc), (aorta.length, r_asc)],
                     aorta.length)

    def takeoff(s: float, lean: np.ndarray, out_weight: float = 0.5) -> np.ndarray:
        """Initial direction of a branch leaving the arch's outer curvature at arc ``s``."""
        pt, tan = aorta.at(s), aorta.tangent(s)
        out = pt - arch_centre
        out = _unit(out - (out @ tan) * tan)
        return _unit(out_weight * out + SUPERIOR + lean)

    def clear(s: float, r_child: float) -> float:
        """Distance along a take-off to get the child's lumen out of the aorta's."""
        return float(r_aorta(s)) + r_child + 1.0

    recs: list = []
    # ---- aortic chain: split at each take-off
    cuts = sorted({s_lsa, s_bct, s_lcca} | ({s_lva} if s_lva is not None else set()))
    bounds = [0.0, *cuts, aorta.length]
    seg_name = {}
    for i in range(len(bounds) - 1):
        if i == 0:
            nm = "aorta_descending"
        elif i == len(bounds) - 2:
            nm = "aorta_ascending"
        else:
            nm = f"aorta_arch_{i}"
        pts, s = aorta.piece(bounds[i], bounds[i + 1])
        recs.append((nm, Label.AORTA, pts, r_aorta(s), seg_name.get(bounds[i])))
        seg_name[bounds[i + 1]] = nm

    # ---- carotid bifurcations and vertebral landmarks
    y_bif = p.carotid_bifurcation_y_mm
    c_r = np.array([-p.rcca_lateral_mm, y_bif, p.carotid_bifurcation_height_mm])
    c_l = np.array([p.lcca_lateral_mm, y_bif + 1.0,
                    p.carotid_bifurcation_height_mm + p.left_bifurcation_offset_mm])

    # ---- BCT -> RSA (+RVA) and RCCA
    o_b = aorta.at(s_bct)
    d_b = takeoff(s_bct, 0.35 * RIGHT + 0.1 * POSTERIOR)
    e_b = o_b + d_b * clear(s_bct, p.bct_radius_mm)
    bx = min(-p.bct_bifurcation_lateral_mm, o_b[0] - 6.0)
    by = o_b[1] + 8.0
    rest = p.bct_length_mm ** 2 - (bx - o_b[0]) ** 2 - (by - o_b[1]) ** 2
    bz = max(o_b[2] + math.sqrt(max(rest, (0.5 * p.bct_length_mm) ** 2)), e_b[2] + 10.0)
    b_r = np.array([bx, by, bz])
    pts, rad = _vessel([o_b, e_b, b_r], [(0, p.bct_radius_mm), (-1, 0.92 * p.bct_radius_mm)],
                       d_b, _unit(SUPERIOR + 0.3 * RIGHT))
    recs.append(("BCT", Label.BCT, pts, rad, seg_name[s_bct]))

    rsa = _Path(_catmull_rom(
        [b_r, b_r + 10 * RIGHT + 7 * SUPERIOR + 3 * POSTERIOR,
         b_r + 0.45 * p.rsa_length_mm * RIGHT + 9 * SUPERIOR + 7 * POSTERIOR,
         b_r + 0.85 * p.rsa_length_mm * RIGHT - 4 * SUPERIOR + 12 * POSTERIOR],
        _unit(RIGHT + SUPERIOR)))
    rsa_r = _taper([(0, p.rsa_radius_mm), (-1, 0.8 * p.rsa_radius_mm)], rsa.length)
    s_rva = min(p.rva_origin_mm, 0.5 * rsa.length)
    for nm, (a, b), parent in (("RSA", (0, s_rva), "BCT"), ("RSA_2", (s_rva, rsa.length), "RSA")):
        pts, s = rsa.piece(a, b)
        recs.append((nm, Label.RSA, pts, rsa_r(s), parent))
    recs.append(("RVA", Label.RVA, *_vertebral(p, -1, rsa.at(s_rva), float(rsa_r(s_rva)),
                                               p.rva_radius_mm, c_r, from_arch=False), "RSA"))

    pts, rad = _vessel([b_r, b_r + 25 * SUPERIOR, 0.45 * b_r + 0.55 * c_r, c_r],
                       [(0, p.rcca_radius_mm), (-1, 0.95 * p.rcca_radius_mm)],
                       SUPERIOR, SUPERIOR)
    recs.append(("RCCA", Label.RCCA, pts, rad, "BCT"))

    # ---- LCCA (from the arch, or from the BCT's origin in a bovine arch)
    o_l = aorta.at(s_lcca)
    if p.bovine:
        d_l = takeoff(s_lcca, 0.6 * LEFT, out_weight=0.3)
        e_l = o_l + d_l * clear(s_lcca, p.lcca_radius_mm)
        over = np.array([o_l[0] + 10.0, o_l[1] + 3.0, z_top + r_arch + p.lcca_radius_mm + 6.0])
        way = [o_l, e_l, over]
    else:
        d_l = takeoff(s_lcca, 0.1 * LEFT + 0.05 * POSTERIOR)
        e_l = o_l + d_l * clear(s_lcca, p.lcca_radius_mm)
        way = [o_l, e_l]
    mid = np.array([c_l[0] - 4.0, c_l[1] + 2.0, 0.5 * (way[-1][2] + c_l[2])])
    pts, rad = _vessel([*way, mid, c_l], [(0, p.lcca_radius_mm), (-1, 0.95 * p.lcca_radius_mm)],
                       d_l, SUPERIOR)
    recs.append(("LCCA", Label.LCCA, pts, rad, seg_name[s_lcca]))

    # ---- LVA from the arch (then the LSA has none)
    if s_lva is not None:
        o_v = aorta.at(s_lva)
        d_v = takeoff(s_lva, 0.1 * LEFT + 0.2 * POSTERIOR)
        recs.append(("LVA", Label.LVA, *_vertebral(p, +1, o_v, float(r_aorta(s_lva)),
                                                   p.lva_radius_mm, c_l, from_arch=True, d0=d_v),
                     seg_name[s_lva]))

    # ---- LSA (+LVA)
    o_s = aorta.at(s_lsa)
    d_s = takeoff(s_lsa, 0.3 * LEFT + 0.15 * POSTERIOR)
    e_s = o_s + d_s * clear(s_lsa, p.lsa_radius_mm)
    rise = max(e_s[2] - o_s[2] + 10.0, 28.0)
    lsa = _Path(_catmull_rom(
        [o_s, e_s, o_s + rise * SUPERIOR + 10 * LEFT + 4 * POSTERIOR,
         o_s + (rise + 4) * SUPERIOR + 0.42 * p.lsa_length_mm * LEFT + 7 * POSTERIOR,
         o_s + (rise - 8) * SUPERIOR + 0.8 * p.lsa_length_mm * LEFT + 10 * POSTERIOR], d_s))
    lsa_r = _taper([(0, p.lsa_radius_mm), (-1, 0.8 * p.lsa_radius_mm)], lsa.length)
    if s_lva is None:
        s_v = min(max(p.lva_origin_mm, lsa.nearest_s(e_s) + 4.0), 0.6 * lsa.length)
        for nm, (a, b), parent in (("LSA", (0, s_v), "aorta_descending"),
                                   ("LSA_2", (s_v, lsa.length), "LSA")):
            pts, s = lsa.piece(a, b)
            recs.append((nm, Label.LSA, pts, lsa_r(s), parent))
        recs.append(("LVA", Label.LVA, *_vertebral(p, +1, lsa.at(s_v), float(lsa_r(s_v)),
                                                   p.lva_radius_mm, c_l, from_arch=False), "LSA"))
    else:
        pts, s = lsa.piece(0, lsa.length)
        recs.append(("LSA", Label.LSA, pts, lsa_r(s), "aorta_descending"))

    # ---- carotid bifurcations: ICA (with its Weibel-Fields shape) and ECA per side
    for side, sign, c, parent in (("R", -1, c_r, "RCCA"), ("L", +1, c_l, "LCCA")):
        low = side.lower()
        r_ica = getattr(p, f"{low}ica_radius_mm")
        r_eca = getattr(p, f"{low}eca_radius_mm")
        pts, rad = _ica(p, sign, c, r_ica, getattr(p, f"{low}ica_tortuosity"),
                        getattr(p, f"{low}ica_tortuosity_height_mm"),
                        getattr(p, f"{low}ica_tortuosity_size"),
                        getattr(p, f"{low}ica_tortuosity_direction_deg"))
        recs.append((f"{side}ICA", Label(f"{side}ICA"), pts, rad, parent))
        lat = sign * LEFT
        le = p.eca_length_mm
        pts, rad = _vessel([c, c - 3 * lat + 5 * ANTERIOR + 16 * SUPERIOR,
                            c - 2 * lat + 12 * ANTERIOR + 0.6 * le * SUPERIOR,
                            c + 5 * lat + 18 * ANTERIOR + 0.95 * le * SUPERIOR],
                           [(0, r_eca), (-1, 0.7 * r_eca)],
                           _unit(SUPERIOR + 0.3 * ANTERIOR - 0.15 * lat))
        recs.append((f"{side}ECA", Label(f"{side}ECA"), pts, rad, parent))

    # ---- measured anatomy for the metadata
    def angle(s: float, d: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip(aorta.tangent(s) @ d, -1, 1))))

    measured = {
        "arch_elevation_mm": float(z_top - o_b[2]),
        "lcca_diameter_mm": 2 * p.lcca_radius_mm,
        # angle a device coming up the descending aorta must turn through into each vessel
        "takeoff_angle_deg": {"BCT": angle(s_bct, d_b), "LCCA": angle(s_lcca, d_l),
                              "LSA": angle(s_lsa, d_s)},
    }
    return recs, measured


def _vertebral(p: NeckParams, sign: int, origin: np.ndarray, r_parent: float, r_va: float,
               cbif: np.ndarray, from_arch: bool, d0: np.ndarray | None = None):
    """V1-V3 of a vertebral artery: up to the C6 transverse foramen (C5 when it comes off the
    arch, as such vertebrals often do), up the foramina, round the atlas to the foramen
    magnum."""
    x = 0.78 * (p.lcca_lateral_mm if sign > 0 else p.rcca_lateral_mm)
    y = cbif[1] + 16.0
    entry_z = cbif[2] - p.vertebral_entry_depth_mm + (12.0 if from_arch else 0.0)
    d0 = _unit(SUPERIOR + 0.15 * POSTERIOR) if d0 is None else d0
    exit_ = origin + d0 * (r_parent + r_va + 2.0)
    f6 = np.array([sign * x, y, entry_z])
    f4 = np.array([sign * (x + 1.0), y + 1.0, cbif[2] + 5.0])
    f2 = np.array([sign * (x + 3.0), y + 3.0, cbif[2] + 40.0])
    atlas = np.array([sign * (x + 10.0), y + 8.0, cbif[2] + 52.0])
    groove = np.array([sign * (x + 4.0), y + 22.0, cbif[2] + 58.0])
    magnum = np.array([sign * 9.0, y + 22.0, cbif[2] + 66.0])
    mid_v1 = 0.5 * (exit_ + f6)
    return _vessel([origin, exit_, mid_v1, f6, f4, f2, atlas, groove, magnum],
                   [(0, 1.05 * r_va), (-1, 0.9 * r_va)], d0)


def _ica(p: NeckParams, sign: int, c: np.ndarray, r: float, kind: str, height: float,
         size: float, direction_deg: float):
    """Cervical ICA (bulb, then its Weibel-Fields shape), petrous and cavernous segments."""
    lat = sign * LEFT
    med = -lat
    hc = p.ica_cervical_height_mm
    bulb = c + 1.5 * lat + 3.0 * POSTERIOR + 10.0 * SUPERIOR
    skull = c + 5.0 * lat + 11.0 * POSTERIOR + hc * SUPERIOR
    axis = _unit(skull - bulb)
    n0 = _unit(lat - (lat @ axis) * axis)
    p0 = np.cross(axis, n0) * (1 if sign > 0 else -1)  # posterior-ish, normal to axis and n0
    p0 = p0 if p0 @ POSTERIOR > 0 else -p0
    phi = math.radians(direction_deg)
    bulge = _unit(math.cos(phi) * n0 + math.sin(phi) * p0)
    feature, span = np.empty((0, 3)), 0.0
    if kind != "straight":
        room = np.linalg.norm(skull - bulb)
        _, span = _ica_feature(kind, bulb, axis, bulge, size, r, lat + POSTERIOR)
        start = float(np.clip(height - 10.0, 8.0, max(8.0, room - span - 8.0)))
        feature, span = _ica_feature(kind, bulb + start * axis, axis, bulge, size, r,
                                      lat + POSTERIOR)
    cervical = [c, bulb, *feature] if len(feature) else [c, bulb, 0.5 * (bulb + skull)
                                                          + 1.5 * lat]
    mtot = abs(skull[0]) - 13.0  # the cavernous ICAs lie ~13 mm from the midline
    pet1 = skull + 10.0 * SUPERIOR + 2.0 * ANTERIOR
    pet2 = pet1 + 0.7 * mtot * med + 16.0 * ANTERIOR + 3.0 * SUPERIOR
    lac = pet2 + 0.3 * mtot * med + 4.0 * ANTERIOR + 9.0 * SUPERIOR
    cav = lac + 12.0 * ANTERIOR + 2.0 * SUPERIOR
    genu = cav + 3.0 * ANTERIOR + 8.0 * SUPERIOR
    term = genu + 7.0 * POSTERIOR + 5.0 * SUPERIOR + 1.0 * lat
    path = _Path(_catmull_rom([*cervical, skull, pet1, pet2, lac, cav, genu, term],
                              _unit(SUPERIOR + 0.25 * POSTERIOR + 0.1 * lat)))
    s_skull = path.nearest_s(skull)
    s_cav = path.nearest_s(cav)
    taper = _taper([(0, 1.2 * r), (7, 1.25 * r), (18, r), (s_skull, 0.95 * r),
                    (s_cav, 0.88 * r), (path.length, 0.8 * r)], path.length)
    pts, s = path.piece(0, path.length)
    return pts, taper(s)


def build_neck(params: NeckParams, name: str = "neck",
               metadata: dict | None = None) -> VesselTree:
    """The neck tree described by ``params`` (no randomness here)."""
    recs, measured = _neck_records(params)
    meta = {"kind": "neck", **(metadata or {}), **asdict(params), **measured}
    return VesselTree.from_rooted_polylines(recs, frame=CoordinateFrame.standard("LPS"),
                                            name=name, metadata=meta)


def synth_neck(seed: int, **overrides) -> VesselTree:
    """A neck tree (aortic arch to intracranial ICAs) drawn from ``seed``; overrides force
    :class:`NeckParams` fields (``arch_type="III", bovine=True``)."""
    params = NeckParams.draw(np.random.default_rng(seed), **overrides)
    return build_neck(params, name=f"neck_{seed}", metadata={"seed": seed})


# ====================================================================== body
def build_body(params: BodyParams, name: str = "body",
               metadata: dict | None = None) -> VesselTree:
    """The body tree described by ``params``: right femoral (root, the insertion) up the right
    iliacs and the aorta to the top of the descending aorta, with the left leg and both internal
    iliacs."""
    p = params
    lt, la = p.thoracic_length_mm, p.abdominal_length_mm
    top = np.array([p.top_x_mm, p.top_y_mm, 0.0])
    hiatus = np.array([p.hiatus_x_mm, p.top_y_mm - 4.0, -lt])
    bif = np.array([p.aortic_bifurcation_x_mm, hiatus[1] - p.lordosis_mm, -lt - la])
    renal = np.array([0.5 * (hiatus[0] + bif[0]), hiatus[1] - 0.4 * p.lordosis_mm, -lt - 45.0])
    mid_thor = 0.5 * (top + hiatus) + np.array([p.thoracic_sway_mm, 3.0, 0.0])
    # the top 25 mm run straight up, as the neck's descending aorta leaves its lower end
    aorta = _Path(_catmull_rom([bif, renal, hiatus, mid_thor, top - 25.0 * SUPERIOR, top],
                               SUPERIOR, SUPERIOR))
    s_hiatus = aorta.nearest_s(hiatus)
    r_aorta = _taper([(0, p.aorta_bifurcation_radius_mm),
                      (aorta.nearest_s(renal), 0.5 * (p.aorta_bifurcation_radius_mm
                                                      + p.aorta_hiatus_radius_mm)),
                      (s_hiatus, p.aorta_hiatus_radius_mm),
                      (aorta.length, p.aorta_top_radius_mm)], aorta.length)

    legs = {}
    for side, sign in (("R", -1), ("L", +1)):
        low = side.lower()
        lat = sign * LEFT
        length = getattr(p, f"{low}cia_length_mm")
        ang = math.radians(getattr(p, f"{low}cia_angle_deg"))
        d_cia = _unit(math.sin(ang) * lat + 0.15 * POSTERIOR - math.cos(ang) * SUPERIOR)
        ibif = bif + length * d_cia
        r_cia = getattr(p, f"{low}cia_radius_mm")
        r_eia = getattr(p, f"{low}eia_radius_mm")
        r_fa = getattr(p, f"{low}fa_radius_mm")
        cia = _vessel([bif, bif + 0.5 * length * d_cia + 2.0 * lat, ibif],
                      [(0, r_cia), (-1, 0.95 * r_cia)], d_cia)
        iia = _vessel([ibif, ibif - 6.0 * lat + 12.0 * POSTERIOR - 14.0 * SUPERIOR,
                       ibif - 8.0 * lat + 22.0 * POSTERIOR - 0.8 * p.iia_length_mm * SUPERIOR],
                      [(0, p.iia_radius_mm), (-1, 0.8 * p.iia_radius_mm)])
        lateral, drop, ant = p.eia_lateral_mm, p.eia_drop_mm, p.eia_anterior_mm
        groin = ibif + lateral * lat + ant * ANTERIOR - drop * SUPERIOR
        # the EIA curves down into the femoral over the pelvic brim: one tangent at the groin
        at_groin = _unit(INFERIOR + 0.35 * lat + 0.3 * ANTERIOR)
        eia = _vessel([ibif, ibif + 10.0 * lat + 6.0 * ANTERIOR - 28.0 * SUPERIOR,
                       ibif + 0.75 * lateral * lat + 0.7 * ant * ANTERIOR - 0.7 * drop * SUPERIOR,
                       groin], [(0, r_eia), (-1, 0.97 * r_eia)], d_cia, at_groin)
        lf = p.cfa_length_mm
        fa = _vessel([groin, groin + 1.0 * lat + 3.0 * ANTERIOR - 0.5 * lf * SUPERIOR,
                      groin - 1.0 * lat + 2.0 * ANTERIOR - lf * SUPERIOR],
                     [(0, r_fa), (-1, 0.97 * r_fa)], at_groin, INFERIOR)
        legs[side] = {"CIA": cia, "IIA": iia, "EIA": eia, "FA": fa}

    def rev(pr):
        return pr[0][::-1], pr[1][::-1]

    r = legs["R"]
    recs = [("RFA", Label.RFA, *rev(r["FA"]), None),
            ("REIA", Label.REIA, *rev(r["EIA"]), "RFA"),
            ("RIIA", Label.RIIA, *r["IIA"], "REIA"),
            ("RCIA", Label.RCIA, *rev(r["CIA"]), "REIA")]
    for nm, (a, b), parent in (("aorta_abdominal", (0, s_hiatus), "RCIA"),
                               ("aorta_thoracic", (s_hiatus, aorta.length), "aorta_abdominal")):
        pts, s = aorta.piece(a, b)
        recs.append((nm, Label.AORTA, pts, r_aorta(s), parent))
    left = legs["L"]
    recs += [("LCIA", Label.LCIA, *left["CIA"], "RCIA"),
             ("LIIA", Label.LIIA, *left["IIA"], "LCIA"),
             ("LEIA", Label.LEIA, *left["EIA"], "LCIA"),
             ("LFA", Label.LFA, *left["FA"], "LEIA")]
    meta = {"kind": "body", **(metadata or {}), **asdict(p)}
    return VesselTree.from_rooted_polylines(recs, frame=CoordinateFrame.standard("LPS"),
                                            name=name, metadata=meta)


def synth_body(seed: int, **overrides) -> VesselTree:
    """A body tree (right femoral insertion to the top of the descending aorta) from ``seed``;
    overrides force :class:`BodyParams` fields."""
    params = BodyParams.draw(np.random.default_rng(seed), **overrides)
    return build_body(params, name=f"body_{seed}", metadata={"seed": seed})


# ====================================================================== patient
def synth_patient(seed: int, body_seed: int | None = SHARED_BODY_SEED,
                  neck_overrides: dict | None = None,
                  body_overrides: dict | None = None) -> tuple[VesselTree, FusionReport]:
    """Neck ``seed`` fused with a body tree (:func:`fusion.fuse`).

    As in the paper every patient shares one body (``body_seed``, default
    :data:`SHARED_BODY_SEED`), scaled to fit its neck; ``body_seed=None`` draws the body from
    ``seed`` too.
    """
    neck = synth_neck(seed, **(neck_overrides or {}))
    body = synth_body(seed if body_seed is None else body_seed, **(body_overrides or {}))
    tree, report = fuse(neck, body, name=f"patient_{seed}")
    nm = neck.metadata
    meta = {**tree.metadata, "seed": seed, "body_seed": body.metadata["seed"],
            "arch_type": nm["arch_type"], "bovine": nm["bovine"],
            "lva_from_arch": nm["lva_from_arch"], "rica_tortuosity": nm["rica_tortuosity"],
            "lica_tortuosity": nm["lica_tortuosity"]}
    return replace(tree, metadata=meta), report


# ====================================================================== checks
def lumen_clashes(tree: VesselTree, slack: float = 4.0) -> list[tuple[str, float, str, float,
                                                                     float]]:
    """Places where one vessel runs inside another (or itself) away from where they join.

    Two centerline points clash when their lumens overlap (distance < r1 + r2) although the
    path between them along the tree is longer than ``slack * (r1 + r2)``: near a shared origin
    or bifurcation lumens overlap by nature, further on they must not. Returns
    ``(branch, arc_mm, other_branch, other_arc_mm, overlap_mm)``, worst first, one per branch
    pair.
    """
    br = tree.branches
    depth = {tree.root_node: 0.0}
    todo = [tree.root_node]
    out: dict[int, list[int]] = {}
    for k, b in enumerate(br):
        out.setdefault(b.start_node, []).append(k)
    while todo:
        n = todo.pop()
        for i in out.get(n, []):
            depth[br[i].end_node] = depth[n] + br[i].length
            todo.append(br[i].end_node)
    ending = {b.end_node: i for i, b in enumerate(br)}
    chains = []
    for b in br:
        chain, node = [], b.start_node
        while node in ending:
            chain.append(ending[node])
            node = br[ending[node]].start_node
        chains.append(chain[::-1])
    nb = len(br)
    common = np.full((nb, nb), np.inf)  # depth of the deepest point two branches share
    for i in range(nb):
        for j in range(nb):
            if i == j:
                continue
            if i in chains[j]:
                common[i, j] = depth[br[i].end_node]
            elif j in chains[i]:
                common[i, j] = depth[br[j].end_node]
            else:
                fi, fj = chains[i] + [i], chains[j] + [j]
                k = 0
                while fi[k] == fj[k]:
                    k += 1
                common[i, j] = depth[br[fi[k]].start_node]
    pts = np.concatenate([b.points for b in br])
    rad = np.concatenate([b.radii for b in br])
    bid = np.concatenate([np.full(len(b.points), i) for i, b in enumerate(br)])
    arc = np.concatenate([b.arc_length for b in br])
    dist_root = np.array([depth[br[i].start_node] for i in bid]) + arc
    pairs = cKDTree(pts).query_pairs(2 * float(rad.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.linalg.norm(pts[i] - pts[j], axis=1)
    reach = rad[i] + rad[j]
    shared = np.minimum(np.minimum(dist_root[i], dist_root[j]), common[bid[i], bid[j]])
    along = dist_root[i] + dist_root[j] - 2 * shared
    bad = np.flatnonzero((gap < reach) & (along > slack * reach))
    found: dict[tuple[int, int], tuple] = {}
    for k in bad[np.argsort(gap[bad] - reach[bad])]:
        key = (min(bid[i[k]], bid[j[k]]), max(bid[i[k]], bid[j[k]]))
        if key not in found:
            found[key] = (br[bid[i[k]]].name, float(arc[i[k]]), br[bid[j[k]]].name,
                          float(arc[j[k]]), float(reach[k] - gap[k]))
    return sorted(found.values(), key=lambda c: -c[4])
