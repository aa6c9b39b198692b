"""The part catalog (YAML, docs/contracts.md "Catalog"): loading and validation.

    hand: paper            # or a path to a hand YAML
    parts:
      - id: door-mirror-l  # [a-z0-9-]+, unique
        mesh: parts/mirror.stl        # exactly one of mesh | capture
        unit: mm           # m (default) | mm
        mass_kg: 2.32      # optional for meshes (then density_kg_m3 is required)
        friction: 2.86     # mu between the finger pads and this part
        com_m: [0, 0, 0.01]  # optional, meshes: centre of mass in the file's axes [m] (open meshes)
        uncertainty: {com_m: 0.004}   # optional: overrides of the top-level model

    uncertainty:           # optional, the defaults of every part (jaxgrasp.robust.DEFAULTS)
      position_m: [0.001, 0.001, 0.001]   # σ of the part's position at pick time, world x y z
      rotation_deg: 1.0    # σ of its orientation (each rotation-vector component)
      friction_rel: 0.2    # relative σ of mu
      mass_rel: 0.05       # relative σ of the mass
      com_m: 0.002         # σ of the centre of mass (captures: 0.005 unless set)
      contact_m: 0.0005    # σ of a fingertip's landing point
      samples: 256         # N samples of the robust metric

Every problem is a :class:`CatalogError` naming the catalog file, the part (index and id) and
the field. :func:`load_catalog` collects the per-part problems instead of stopping at the
first, so a batch can report and skip bad parts while it processes the rest.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

from jaxgrasp import robust
from jaxgrasp._validate import load_yaml_mapping

PART_KEYS = {"id", "mesh", "capture", "unit", "mass_kg", "density_kg_m3", "friction", "uncertainty", "com_m"}
TOP_KEYS = {"hand", "parts", "uncertainty"}
ID_RE = re.compile(r"[a-z0-9][a-z0-9-]*")


class CatalogError(ValueError):
    """A problem with the catalog file or one of its parts (the message names both)."""


@dataclasses.dataclass(frozen=True)
class PartSpec:
    """One catalog entry, validated; paths are absolute."""

    id: str
    source: str  #: "mesh" | "capture"
    path: Path  #: the mesh file or the capture folder
    unit: str  #: "m" | "mm" (scale of the mesh / capture geometry)
    friction: float
    mass_kg: float | None = None
    density_kg_m3: float | None = None
    uncertainty: robust.Uncertainty | None = None  #: defaults ← catalog top level ← this part
    com_m: tuple | None = None  #: (3,) centre of mass in the mesh file's axes [m], meshes only

    @property
    def scale(self) -> float:
        return 1e-3 if self.unit == "mm" else 1.0


@dataclasses.dataclass(frozen=True)
class Catalog:
    path: Path
    hand: str  #: "paper" or an absolute path to a hand YAML
    parts: tuple  #: valid :class:`PartSpec` entries, in file order
    errors: tuple  #: (part label, message) for every entry that failed validation


def _positive(where: str, key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise CatalogError(f"{where}: {key}: must be a number > 0, got {v!r}")
    return float(v)


def _uncertainty_overrides(where: str, raw) -> dict:
    """An ``uncertainty`` mapping's entries, keys checked (values by :func:`_uncertainty`)."""
    if not isinstance(raw, dict):
        raise CatalogError(
            f"{where}: uncertainty: expected a mapping of {', '.join(robust.UNCERTAINTY_FIELDS)}, got {raw!r}"
        )
    unknown = sorted(str(k) for k in set(raw) - set(robust.UNCERTAINTY_FIELDS))
    if unknown:
        raise CatalogError(
            f"{where}: uncertainty: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(robust.UNCERTAINTY_FIELDS)})"
        )
    return dict(raw)


def _uncertainty(where: str, source: str, top: dict, own: dict) -> robust.Uncertainty:
    base = dict(robust.DEFAULTS, **({"com_m": robust.CAPTURE_COM_M} if source == "capture" else {}))
    try:
        return robust.uncertainty(**{**base, **top, **own}, where=f"{where}: uncertainty")
    except ValueError as exc:
        raise CatalogError(str(exc)) from None


def _part(where: str, entry, base: Path, seen: set, top_uncertainty: dict | None = None) -> PartSpec:
    if not isinstance(entry, dict):
        raise CatalogError(f"{where}: expected a mapping with id, mesh|capture, friction, got {type(entry).__name__}")
    unknown = sorted(set(entry) - PART_KEYS)
    if unknown:
        raise CatalogError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(PART_KEYS))})")
    pid = entry.get("id")
    if not isinstance(pid, str) or not ID_RE.fullmatch(pid):
        raise CatalogError(f"{where}: id: must match [a-z0-9-]+, got {pid!r}")
    if pid in seen:
        raise CatalogError(f"{where}: id: duplicate part id {pid!r}")
    has = [k for k in ("mesh", "capture") if k in entry]
    if len(has) != 1:
        raise CatalogError(f"{where}: exactly one of mesh | capture is required, got {has or 'neither'}")
    source = has[0]
    raw = entry[source]
    if not isinstance(raw, str) or not raw:
        raise CatalogError(f"{where}: {source}: expected a path, got {raw!r}")
    path = (base / raw).resolve()
    if source == "mesh" and not path.is_file():
        raise CatalogError(f"{where}: mesh: file not found: {path}")
    if source == "capture" and not path.is_dir():
        raise CatalogError(f"{where}: capture: folder not found: {path}")
    unit = entry.get("unit", "m")
    if unit not in ("m", "mm"):
        raise CatalogError(f"{where}: unit: expected m or mm, got {unit!r}")
    if "friction" not in entry:
        raise CatalogError(f"{where}: friction: missing (the pad-part friction coefficient mu)")
    friction = _positive(where, "friction", entry["friction"])
    mass = _positive(where, "mass_kg", entry["mass_kg"]) if "mass_kg" in entry else None
    density = _positive(where, "density_kg_m3", entry["density_kg_m3"]) if "density_kg_m3" in entry else None
    if mass is None and (source == "capture" or density is None):
        need = "mass_kg" if source == "capture" else "mass_kg or density_kg_m3"
        raise CatalogError(f"{where}: {need}: missing")
    com = None
    if "com_m" in entry:
        v = entry["com_m"]
        if source != "mesh":
            raise CatalogError(f"{where}: com_m: only for meshes (a capture's centre of mass is estimated)")
        if not (isinstance(v, list) and len(v) == 3 and all(
                not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x) for x in v)):  # fmt: skip
            raise CatalogError(f"{where}: com_m: expected [x, y, z] in metres (3 finite numbers), got {v!r}")
        com = tuple(float(x) for x in v)
    own = _uncertainty_overrides(where, entry["uncertainty"]) if "uncertainty" in entry else {}
    unc = _uncertainty(where, source, top_uncertainty or {}, own)
    return PartSpec(pid, source, path, unit, friction, mass, density, unc, com)


def load_catalog(path) -> Catalog:
    """Read and validate a catalog. Raises CatalogError when the file itself is unusable;
    problems of single parts land in ``Catalog.errors`` and the part is left out."""
    path = Path(path)
    data = load_yaml_mapping(path, what="catalog file", error=CatalogError)
    unknown = sorted(set(data) - TOP_KEYS)
    if unknown:
        raise CatalogError(f"{path}: unknown key(s) {', '.join(unknown)} (allowed: hand, parts, uncertainty)")
    top = _uncertainty_overrides(str(path), data["uncertainty"]) if "uncertainty" in data else {}
    if top:  # the top level's own values, checked once for the file (not once per part)
        _uncertainty(str(path), "mesh", top, {})
    hand = data.get("hand", "paper")
    if not isinstance(hand, str) or not hand:
        raise CatalogError(f"{path}: hand: expected 'paper' or a path to a hand YAML, got {hand!r}")
    if hand != "paper":
        hp = (path.parent / hand).resolve()
        if not hp.is_file():
            raise CatalogError(f"{path}: hand: file not found: {hp}")
        hand = str(hp)
    entries = data.get("parts")
    if not isinstance(entries, list) or not entries:
        raise CatalogError(f"{path}: parts: expected a non-empty list")
    parts, errors, seen = [], [], set()
    for k, entry in enumerate(entries):
        label = f"parts[{k}]" + (
            f" ({entry['id']})" if isinstance(entry, dict) and isinstance(entry.get("id"), str) else ""
        )
        try:
            spec = _part(f"{path}: {label}", entry, path.parent, seen, top)
        except CatalogError as exc:
            errors.append((label, str(exc)))
            continue
        seen.add(spec.id)
        parts.append(spec)
    return Catalog(path, hand, tuple(parts), tuple(errors))
