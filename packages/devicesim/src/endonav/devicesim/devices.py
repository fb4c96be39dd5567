"""The device catalogue: guidewires and catheters as data, with their sources.

Units inside endonav are millimetres, seconds and grams, so a pressure of 1 Pa is
1 g / (mm s^2) and a force of 1 g mm / s^2 is 1 micronewton. The paper gives Young's moduli in
MPa (its BeamAdapter scene used kg, mm, s, in which 43e3 means 43 MPa).

A device is a straight rod with a shaped distal tip: its rest curvature is a list of arcs
measured from the distal tip along the device (material coordinate ``u``, mm), each bending in
the device's own d2-d3 plane (about its d1 director). Any other device is a new entry here, not
new code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

INCH_MM = 25.4


@dataclass(frozen=True)
class TipArc:
    """A piece of constant rest curvature between ``u_start`` and ``u_end`` mm from the tip."""

    u_start: float
    u_end: float
    angle_deg: float  # total turning of the tangent over the arc

    @property
    def curvature(self) -> float:
        return math.radians(self.angle_deg) / (self.u_end - self.u_start)


@dataclass(frozen=True)
class DeviceSpec:
    """One endovascular device: geometry, material, tip shape and vertex budget."""

    name: str
    outer_diameter: float  # mm
    inner_diameter: float  # mm (0 for a solid wire; the lumen for a catheter)
    young_modulus: float  # g / (mm s^2) == Pa
    poisson_ratio: float
    density: float  # g / mm^3
    length: float  # full device length, mm (in vitro: wire 1800, catheter 1000)
    n_vertices: int  # simulation budget, spent on the inserted part
    tip_arcs: tuple[TipArc, ...] = ()
    # vertex spacing: h_tip at the distal tip growing linearly to h_shaft over ramp_length;
    # the spacings are then scaled so that n_vertices cover the inserted length exactly.
    h_tip: float = 0.5
    h_shaft: float = 8.0
    ramp_length: float = 60.0
    min_inserted_length: float = 5.0
    # a softer distal section (BeamAdapter's "extremity" modulus; real wires have a floppy
    # tip): over the distal ``soft_tip_length`` mm bending and torsional stiffness are
    # ``soft_tip_scale`` times the shaft's, rising linearly to the shaft's over the next
    # ``soft_tip_ramp`` mm. 0 (the default): uniform.
    soft_tip_length: float = 0.0
    soft_tip_scale: float = 1.0
    soft_tip_ramp: float = 5.0
    # the blood the device moves with: what fills its lumen and the added mass of what it
    # displaces sideways (see effective_mass_per_length)
    fluid_density: float = 1.06e-3  # g/mm^3, blood
    sources: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        checks = {
            "outer_diameter": self.outer_diameter > 0,
            "inner_diameter": 0 <= self.inner_diameter < self.outer_diameter,
            "young_modulus": self.young_modulus > 0,
            "poisson_ratio": -1 < self.poisson_ratio < 0.5,
            "density": self.density > 0,
            "length": self.length > self.min_inserted_length,
            "n_vertices": 3 <= self.n_vertices <= 4096,
            "h_tip": 0 < self.h_tip <= self.h_shaft,
            "ramp_length": self.ramp_length > 0,
            "soft_tip_length": 0 <= self.soft_tip_length < self.length,
            "soft_tip_scale": 0 < self.soft_tip_scale <= 1,
            "soft_tip_ramp": self.soft_tip_ramp > 0,
        }
        for key, ok in checks.items():
            value = getattr(self, key)
            if not (ok and math.isfinite(float(value))):
                raise ValueError(f"device {self.name!r}: invalid {key} = {value!r}")
        if len(self.tip_arcs) > MAX_TIP_ARCS:
            raise ValueError(f"device {self.name!r}: at most {MAX_TIP_ARCS} tip arcs")
        for arc in self.tip_arcs:
            if not (0 <= arc.u_start < arc.u_end <= self.length):
                raise ValueError(f"device {self.name!r}: tip arc {arc} outside the device")

    # section properties -------------------------------------------------------------------
    @property
    def radius(self) -> float:
        return 0.5 * self.outer_diameter

    @property
    def area(self) -> float:
        return math.pi / 4 * (self.outer_diameter**2 - self.inner_diameter**2)

    @property
    def second_moment(self) -> float:
        """I = pi/64 (D^4 - d^4), mm^4."""
        return math.pi / 64 * (self.outer_diameter**4 - self.inner_diameter**4)

    @property
    def polar_moment(self) -> float:
        return 2.0 * self.second_moment

    @property
    def shear_modulus(self) -> float:
        return self.young_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def bending_stiffness(self) -> float:
        """EI in g mm^3 / s^2 (1e-9 N m^2)."""
        return self.young_modulus * self.second_moment

    def stiffness_scale(self, u: float) -> float:
        """Bending / torsional stiffness at ``u`` mm from the distal tip relative to the
        shaft's (the soft distal section; the kernels' ``stiffness_scale``)."""
        if self.soft_tip_length <= 0 or u >= self.soft_tip_length + self.soft_tip_ramp:
            return 1.0
        t = min(max((u - self.soft_tip_length) / self.soft_tip_ramp, 0.0), 1.0)
        return self.soft_tip_scale + (1.0 - self.soft_tip_scale) * t

    @property
    def torsional_stiffness(self) -> float:
        return self.shear_modulus * self.polar_moment

    @property
    def axial_stiffness(self) -> float:
        return self.young_modulus * self.area

    @property
    def mass_per_length(self) -> float:
        return self.density * self.area

    @property
    def effective_mass_per_length(self) -> float:
        """rho A plus the blood that moves with the device: its lumen's, and the added mass
        of a circular cylinder moving sideways in a fluid, rho_f pi D^2 / 4 (added-mass
        coefficient 1; Newman, Marine Hydrodynamics, 1977, sec. 4.13). For the catheter this
        is 9x its own mass (2.1e-3 vs 2.4e-4 g/mm), for the wire 1.2x. The simulated rod is
        quasi-static, so this only sets how far a released curve springs in one substep:
        with the bare polymer mass a catheter tip laid straight jumped 5.8 mm in 1/150 s and
        faulted (README, Wall)."""
        return self.mass_per_length + self.fluid_density * math.pi / 4 * (
            self.inner_diameter**2 + self.outer_diameter**2)


MAX_TIP_ARCS = 4

GUIDEWIRE_0035 = DeviceSpec(
    name="guidewire_0035",
    outer_diameter=0.035 * INCH_MM,  # 0.889 mm
    inner_diameter=0.0,
    young_modulus=43e6,  # 43 MPa, paper (BeamAdapter scene value, Jackson 2023)
    poisson_ratio=0.33,  # nitinol, typical
    density=6.45e-3,  # nitinol 6.45 g/cm^3
    length=1800.0,  # in vitro wire, paper: 180 cm
    n_vertices=120,  # paper
    # Terumo Radifocus angled tip: about 45 degrees over the distal ~3 mm (approximate).
    tip_arcs=(TipArc(0.0, 3.0, 45.0),),
    h_tip=0.5,
    h_shaft=10.0,
    ramp_length=60.0,
    sources=(
        "paper.tex, Testbed/In silico: 0.035\" guidewire, 120 vertices, E = 43 MPa",
        "paper.tex, In vitro: 180 cm 0.035\" guidewire (Terumo)",
        "tip shape: Terumo Radifocus Guide Wire M angled type, ~45 deg (approximate, not "
        "from a datasheet read here)",
    ),
)

MP_CATHETER_0441 = DeviceSpec(
    name="mp_catheter_0441",
    outer_diameter=0.0441 * INCH_MM,  # 1.120 mm
    # lumen: stEVE's example catheter uses ID 1.0 mm inside OD 1.2 mm; it leaves a 0.056 mm
    # radial clearance around the 0.889 mm wire.
    inner_diameter=1.0,
    young_modulus=47e6,  # 47 MPa, paper
    poisson_ratio=0.45,  # polymer, typical
    density=1.2e-3,  # polymer ~1.2 g/cm^3
    length=1000.0,  # in vitro catheter, paper: 100 cm
    n_vertices=160,  # paper
    # multipurpose (MP A) shape: one gentle curve of ~40 degrees about 10-25 mm from the tip
    # (approximate).
    tip_arcs=(TipArc(2.0, 22.0, 40.0),),
    h_tip=0.5,
    h_shaft=8.0,
    ramp_length=60.0,
    sources=(
        "paper.tex, Testbed/In silico: 0.0441\" MP catheter, 160 vertices, E = 47 MPa",
        "paper.tex, In vitro: 100 cm 0.0441\" MP catheter (Terumo)",
        "lumen 1.0 mm: stEVE example catheter (tip_inner_diameter=1.0)",
        "MP tip curve: multipurpose A shape, approximate",
    ),
)

CATALOGUE: dict[str, DeviceSpec] = {d.name: d for d in (GUIDEWIRE_0035, MP_CATHETER_0441)}


def device(name: str) -> DeviceSpec:
    """Look a device up by name; an unknown name is an error that lists the known ones."""
    try:
        return CATALOGUE[name]
    except KeyError:
        raise KeyError(
            f"unknown device {name!r}; the catalogue holds {sorted(CATALOGUE)}"
        ) from None
