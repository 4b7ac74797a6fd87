"""The flange model: outer contour, holes with roles, presets, and the YAML reader.

Convention
----------
Flange frame (``tflange``): origin at the centre of the outer face, z out of the face, x towards
the pin hole (ISO 9787); the face is the plane z = 0; lengths in mm.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ._io import check_known_keys, load_yaml, parse_float
from .errors import InputError

ROLES = ("pin", "bolt")
#: The keys of a flange file and of one of its holes (formats.md).
FLANGE_KEYS = ("name", "units", "outer_diameter", "thickness", "holes")
HOLE_KEYS = ("name", "x", "y", "diameter", "role")
#: Outer diameters a robot mounting flange can have, mm: ISO 9409-1 flanges run from a 20 mm
#: to a 500 mm pitch circle. A value outside is a unit slip (metres, inches, micrometres).
FLANGE_DIAMETER_RANGE_MM = (10.0, 2000.0)


@dataclass(frozen=True)
class Hole:
    """One circular hole in the face: centre ``(x, y)`` in the flange frame (mm), diameter (mm)."""

    name: str
    x: float
    y: float
    diameter: float
    role: str

    @property
    def center(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter


@dataclass(frozen=True)
class FlangeModel:
    """A flange: outer face diameter, optional side-wall thickness, and its holes (mm)."""

    name: str
    outer_diameter: float
    holes: tuple[Hole, ...]
    thickness: float = 0.0

    def __post_init__(self) -> None:
        pins = [h for h in self.holes if h.role == "pin"]
        if len(pins) != 1:
            raise InputError(f"flange '{self.name}': {len(pins)} holes have role 'pin', expected "
                             f"exactly one.")
        if len(self.holes) < 3:
            raise InputError(f"flange '{self.name}': {len(self.holes)} holes, expected the pin "
                             f"hole and at least two bolt holes.")
        R = self.outer_radius
        for h in self.holes:
            if not h.diameter > 0:
                raise InputError(f"flange '{self.name}': hole '{h.name}' has diameter "
                                 f"{h.diameter}, expected a positive diameter (mm).")
            if math.hypot(h.x, h.y) + h.radius >= R:
                raise InputError(f"flange '{self.name}': hole '{h.name}' (centre {h.x}, {h.y}, "
                                 f"Ø{h.diameter}) must lie inside the Ø{self.outer_diameter} face.")
        for i, a in enumerate(self.holes):
            for b in self.holes[i + 1:]:
                if math.hypot(a.x - b.x, a.y - b.y) <= a.radius + b.radius:
                    raise InputError(f"flange '{self.name}': holes '{a.name}' and '{b.name}' "
                                     f"overlap.")
        pin = pins[0]
        if abs(pin.y) > 1e-6 or pin.x <= 0:
            # The frame's x axis points to the pin (ISO 9787); other layouts are a frame choice
            # the user must make explicit, so say so rather than silently rotating.
            raise InputError(f"flange '{self.name}': the pin hole is at ({pin.x}, {pin.y}); the "
                             f"flange frame's +x axis must point to the pin (y = 0, x > 0).")

    @property
    def outer_radius(self) -> float:
        return 0.5 * self.outer_diameter

    @property
    def pin(self) -> Hole:
        return next(h for h in self.holes if h.role == "pin")

    @property
    def bolts(self) -> tuple[Hole, ...]:
        return tuple(h for h in self.holes if h.role == "bolt")

    @property
    def pin_distance(self) -> float:
        """|OO1|, the pin hole's distance from the centre (the paper's d)."""
        return float(math.hypot(self.pin.x, self.pin.y))

    def circles(self) -> list[tuple[str, np.ndarray, float]]:
        """All contours as ``(name, centre_xy (2,), radius)``: the outer rim first, then holes."""
        out = [("outer", np.zeros(2), self.outer_radius)]
        out += [(h.name, h.center, h.radius) for h in self.holes]
        return out

    def to_yaml(self) -> str:
        lines = [f"name: {self.name}", "units: mm", f"outer_diameter: {self.outer_diameter:.6g}",
                 f"thickness: {self.thickness:.6g}", "holes:"]
        for h in self.holes:
            lines.append(f"  - {{name: {h.name}, x: {h.x:.6f}, y: {h.y:.6f}, "
                         f"diameter: {h.diameter:.6g}, role: {h.role}}}")
        return "\n".join(lines) + "\n"


def paper_flange(thickness: float = 0.0) -> FlangeModel:
    """The paper's flange (Fig. 3): Ø50 face, Ø6 pin hole at (+20, 0), four Ø6 bolt holes on the
    Ø40 pitch circle at 45° + k·90° (ISO 9787 pin on +x; the paper's eq. 11 has it on −x)."""
    r = 20.0
    holes = [Hole("pin", r, 0.0, 6.0, "pin")]
    for k in range(4):
        a = math.radians(45.0 + 90.0 * k)
        holes.append(Hole(f"bolt{k + 1}", r * math.cos(a), r * math.sin(a), 6.0, "bolt"))
    return FlangeModel("paper", 50.0, tuple(holes), thickness)


PRESETS = {"paper": paper_flange}


def read_flange(path_or_preset: str | os.PathLike) -> FlangeModel:
    """A flange from a preset name (``paper``) or a flange YAML file (formats.md)."""
    key = str(path_or_preset)
    # an existing file of that name wins; a directory of that name does not hide the preset
    if key in PRESETS and not os.path.isfile(key):
        return PRESETS[key]()
    if not os.path.exists(key) and not key.lower().endswith((".yaml", ".yml")):
        raise InputError(f"flange '{key}' is neither a preset ({', '.join(PRESETS)}) nor an "
                         f"existing YAML file.")
    doc = load_yaml(key, "flange")
    where = f"flange file '{key}'"
    check_known_keys(doc, FLANGE_KEYS, where)
    units = doc.get("units", "mm")
    units = units.lower() if isinstance(units, str) else units
    if units != "mm":
        raise InputError(f"{where}: units is '{units}', expected 'mm'.")
    if "outer_diameter" not in doc:
        raise InputError(f"{where}: missing field 'outer_diameter' (mm).")
    outer = parse_float(doc["outer_diameter"], where, "outer_diameter")
    thickness = parse_float(doc.get("thickness", 0.0) or 0.0, where, "thickness")
    if outer <= 0:
        raise InputError(f"{where}: field 'outer_diameter' is {outer:g}, expected a positive "
                         f"diameter (mm).")
    if thickness < 0:
        raise InputError(f"{where}: field 'thickness' is {thickness:g}, expected 0 or a positive "
                         f"height of the side wall (mm).")
    lo, hi = FLANGE_DIAMETER_RANGE_MM
    if not lo <= outer <= hi:
        raise InputError(f"{where}: field 'outer_diameter' is {outer:g} mm, expected a robot "
                         f"mounting flange of {lo:g} to {hi:g} mm (all lengths in mm; metres or "
                         f"inches by mistake?).")
    raw = doc.get("holes")
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{where}: field 'holes' must be a list of {{name, x, y, diameter, role}}.")
    holes = []
    for i, h in enumerate(raw):
        hw = f"{where}: holes[{i}]"
        if not isinstance(h, dict):
            raise InputError(f"{hw} must be a mapping {{name, x, y, diameter, role}}.")
        check_known_keys(h, HOLE_KEYS, where, f"holes[{i}]")
        for k in ("x", "y", "diameter", "role"):
            if k not in h:
                raise InputError(f"{hw} is missing field '{k}'.")
        if "name" in h and (not isinstance(h["name"], (str, int)) or isinstance(h["name"], bool)
                            or not str(h["name"]).strip()):
            raise InputError(f"{hw}: name is {h['name']!r}, expected a non-empty text.")
        role = str(h["role"]).lower()
        if role not in ROLES:
            raise InputError(f"{hw}: role is '{role}', expected 'pin' or 'bolt'.")
        holes.append(Hole(str(h.get("name", f"hole{i + 1}")), parse_float(h["x"], hw, "x"),
                          parse_float(h["y"], hw, "y"), parse_float(h["diameter"], hw, "diameter"),
                          role))
    names = [h.name for h in holes]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{where}: hole name '{dup}' is used twice, expected unique hole names.")
    name = doc.get("name", os.path.basename(key))
    if not isinstance(name, (str, int, float)) or isinstance(name, bool) or not str(name).strip():
        raise InputError(f"{where}: field 'name' is {name!r}, expected a non-empty text.")
    try:
        return FlangeModel(str(name), outer, tuple(holes), thickness)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
