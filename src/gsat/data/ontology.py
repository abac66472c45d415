"""RELLIS-3D class ontology (ids, names, colours) and the normal / anomalous / ignored mapping."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from gsat.data.frame import DataError

# RELLIS-3D ontology: id -> (name, RGB colour).
RELLIS_CLASSES: dict[int, tuple[str, tuple[int, int, int]]] = {
    0: ("void", (0, 0, 0)),
    1: ("dirt", (108, 64, 20)),
    3: ("grass", (0, 102, 0)),
    4: ("tree", (0, 255, 0)),
    5: ("pole", (0, 153, 153)),
    6: ("water", (0, 128, 255)),
    7: ("sky", (0, 0, 255)),
    8: ("vehicle", (255, 255, 0)),
    9: ("object", (255, 0, 127)),
    10: ("asphalt", (64, 64, 64)),
    12: ("building", (255, 0, 0)),
    15: ("log", (102, 0, 0)),
    17: ("person", (204, 153, 255)),
    18: ("fence", (102, 0, 204)),
    19: ("bush", (255, 153, 204)),
    23: ("concrete", (170, 170, 170)),
    27: ("barrier", (41, 121, 255)),
    31: ("puddle", (134, 255, 239)),
    33: ("mud", (99, 66, 34)),
    34: ("rubble", (110, 22, 138)),
}
CLASS_IDS = {name: cid for cid, (name, _) in RELLIS_CLASSES.items()}

# BEV label classes (DESIGN.md).
UNKNOWN, NORMAL, ANOMALOUS = 0, 1, 2
BEV_CLASS_NAMES = {UNKNOWN: "unknown", NORMAL: "normal", ANOMALOUS: "anomalous"}
BEV_CLASS_COLOURS = {UNKNOWN: (200, 200, 200), NORMAL: (46, 160, 67), ANOMALOUS: (214, 39, 40)}

DEFAULT_NORMAL = (1, 3, 10, 23, 31, 33)  # dirt, grass, asphalt, concrete, puddle, mud
DEFAULT_IGNORED = (0, 7)  # void, sky


@dataclass(frozen=True)
class Ontology:
    """Which semantic ids count as normal, which are ignored; every other id is anomalous."""

    normal: frozenset[int] = frozenset(DEFAULT_NORMAL)
    ignored: frozenset[int] = frozenset(DEFAULT_IGNORED)

    def lut(self) -> np.ndarray:
        """Lookup table (65536,) uint8: semantic id -> 0 ignored, 1 normal, 2 anomalous."""
        table = np.full(1 << 16, ANOMALOUS, dtype=np.uint8)
        table[list(self.ignored)] = UNKNOWN
        table[list(self.normal)] = NORMAL
        return table

    def category(self, semantic: np.ndarray) -> np.ndarray:
        """Per-point category (N,) uint8 for semantic ids (N,)."""
        return self.lut()[np.asarray(semantic, dtype=np.int64) & 0xFFFF]


def class_name(cid: int) -> str:
    """Name of a RELLIS-3D class id ('class-<id>' when unknown)."""
    return RELLIS_CLASSES.get(int(cid), (f"class-{int(cid)}", (0, 0, 0)))[0]


def class_colour(cid: int) -> tuple[int, int, int]:
    """RGB colour of a RELLIS-3D class id (grey when unknown)."""
    return RELLIS_CLASSES.get(int(cid), ("", (128, 128, 128)))[1]


def _ids(values, path: Path, key: str) -> frozenset[int]:
    if not isinstance(values, list):
        raise DataError(f"{path}: '{key}' must be a list of class ids or names")
    out = set()
    for v in values:
        if isinstance(v, bool):
            raise DataError(f"{path}: '{key}' holds {v!r}, not a class id or name")
        if isinstance(v, int):
            if not 0 <= v < 1 << 16:
                raise DataError(f"{path}: '{key}' holds id {v} outside [0, 65535]")
            out.add(v)
        elif isinstance(v, str) and v in CLASS_IDS:
            out.add(CLASS_IDS[v])
        else:
            raise DataError(f"{path}: '{key}' holds {v!r}, not a class id or a RELLIS-3D class name")
    return frozenset(out)


def load_ontology(path: str | Path | None) -> Ontology:
    """Default mapping, or the one of a YAML file with keys `normal` and `ignored` (ids or names)."""
    if not path:
        return Ontology()
    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise DataError(f"{path}: cannot read ontology file: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise DataError(f"{path}: invalid YAML: {exc}") from exc
    if not isinstance(values, dict):
        raise DataError(f"{path}: expected a mapping with keys 'normal' and 'ignored'")
    unknown = set(values) - {"normal", "ignored"}
    if unknown:
        raise DataError(f"{path}: unknown keys {sorted(unknown)} (known: normal, ignored)")
    normal = _ids(values.get("normal", list(DEFAULT_NORMAL)), path, "normal")
    ignored = _ids(values.get("ignored", list(DEFAULT_IGNORED)), path, "ignored")
    both = normal & ignored
    if both:
        raise DataError(f"{path}: ids {sorted(both)} are both normal and ignored")
    return Ontology(normal=normal, ignored=ignored)
