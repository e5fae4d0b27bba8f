"""ANSUR II (2012) per sex: the real population the open population is calibrated to.

The public release (Gordon et al. 2014, "2012 Anthropometric Survey of U.S. Army Personnel",
NATICK/TR-15/007; public domain) has 4,082 men and 1,986 women, millimetres and tenths of a
kilogram. :func:`load_ansur` reads the quantities of :data:`QUANTITIES` into metres / kg /
years, named as :mod:`tailorme.core.anthropometry` measures skins, and :func:`ansur_stats`
gives their means, SDs and correlation matrix. The data folder is ``$TAILORME_ANSUR`` or
``../shared/data/ansur2`` beside the checkout (as the template).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.sex import Sex
from ..errors import InvalidInputError, TailorMeError

#: Quantity -> (ANSUR columns summed, factor to metres / kg / years); bmi is derived.
COLUMNS = {
    "stature": (("stature",), 1e-3),
    "mass": (("weightkg",), 0.1),
    "chest": (("chestcircumference",), 1e-3),
    "waist_navel": (("waistcircumference",), 1e-3),
    "buttock": (("buttockcircumference",), 1e-3),
    "crotch_height": (("crotchheight",), 1e-3),
    "arm_length_skin": (("acromionradialelength", "radialestylionlength"), 1e-3),
    "biacromial": (("biacromialbreadth",), 1e-3),
    "age": (("Age",), 1.0),
}
#: The calibrated quantities (issue 11): body size, girths and skeletal lengths.
QUANTITIES = ("stature", "mass", "bmi", "chest", "waist_navel", "buttock", "crotch_height",
              "arm_length_skin", "biacromial")


def ansur_dir() -> Path:
    """``$TAILORME_ANSUR`` or ``shared/data/ansur2`` beside the checkout (or the cwd)."""
    env = os.environ.get("TAILORME_ANSUR")
    if env:
        return Path(env).expanduser()
    here = Path(__file__).resolve()
    for base in [*here.parents, Path.cwd(), *Path.cwd().parents]:
        cand = base / "shared" / "data" / "ansur2"
        if cand.is_dir():
            return cand
    return Path.cwd().parent / "shared" / "data" / "ansur2"


@dataclass(frozen=True, eq=False)
class Ansur:
    """One sex of ANSUR II: ``values[name]`` (n,) for :data:`COLUMNS` plus ``bmi``."""

    sex: str
    values: dict

    def __len__(self) -> int:
        return len(self.values["stature"])

    def matrix(self, names=QUANTITIES) -> np.ndarray:
        """(n, len(names)) table of the quantities."""
        return np.stack([self.values[k] for k in names], axis=1)


def load_ansur(sex: str, folder: str | os.PathLike | None = None) -> Ansur:
    """Read ``ansur2_{sex}.csv`` (rows with a missing or non-positive value are dropped)."""
    sex = Sex.parse(sex).value
    path = Path(folder or ansur_dir()) / f"ansur2_{sex}.csv"
    if not path.is_file():
        raise TailorMeError(f"ANSUR II table {path} not found (set $TAILORME_ANSUR)")
    with open(path, newline="", encoding="latin-1") as fh:
        rows = list(csv.DictReader(fh))
    need = sorted({c for cols, _ in COLUMNS.values() for c in cols})
    missing = [c for c in need if rows and c not in rows[0]]
    if not rows or missing:
        raise TailorMeError(f"{path}: no rows or missing columns {missing}")
    raw = {}
    for c in need:
        col = []
        for r in rows:
            try:
                col.append(float(r[c]))
            except ValueError:
                col.append(np.nan)
        raw[c] = np.array(col)
    values = {k: sum(raw[c] for c in cols) * f for k, (cols, f) in COLUMNS.items()}
    ok = np.all([np.isfinite(v) & (v > 0) for v in values.values()], axis=0)
    values = {k: v[ok] for k, v in values.items()}
    values["bmi"] = values["mass"] / values["stature"] ** 2
    return Ansur(sex, values)


def table_stats(x: np.ndarray, names) -> dict:
    """Means, SDs (ddof 1) and the correlation matrix of an (n, k) table, as JSON-ready lists."""
    x = np.asarray(x, dtype=np.float64)
    return {"names": list(names), "n": int(len(x)), "mean": x.mean(0).tolist(),
            "sd": x.std(0, ddof=1).tolist(), "corr": np.corrcoef(x.T).tolist()}


def ansur_stats(sex: str, names=QUANTITIES, folder=None) -> dict:
    """:func:`table_stats` of ANSUR II for ``sex``."""
    return table_stats(load_ansur(sex, folder).matrix(names), names)


def compare(sample: dict, reference: dict, mean_sd: float = 0.25, sd_rel: float = 0.15,
            corr_abs: float = 0.1) -> dict:
    """Sample statistics against the reference's (both :func:`table_stats` of the same names).

    Per quantity: ``mean_z`` = (mean - ref mean) / ref SD and ``sd_ratio``; ``corr_max`` the
    largest absolute correlation difference; ``ok`` whether every quantity is within
    ``mean_sd`` SD, ``sd_rel`` relative SD and ``corr_abs`` correlation (issue 11's targets).
    """
    if sample["names"] != reference["names"]:
        raise InvalidInputError("the two tables have different quantities")
    m, s = np.array(sample["mean"]), np.array(sample["sd"])
    rm, rs = np.array(reference["mean"]), np.array(reference["sd"])
    z, ratio = (m - rm) / rs, s / rs
    dc = np.abs(np.array(sample["corr"]) - np.array(reference["corr"]))
    per = {k: {"mean_z": float(z[i]), "sd_ratio": float(ratio[i]),
               "corr_max": float(dc[i].max())} for i, k in enumerate(sample["names"])}
    ok = bool(np.all(np.abs(z) <= mean_sd) and np.all(np.abs(ratio - 1) <= sd_rel)
              and dc.max() <= corr_abs)
    return {"per_quantity": per, "mean_z_max": float(np.abs(z).max()),
            "sd_ratio_range": [float(ratio.min()), float(ratio.max())],
            "corr_diff_max": float(dc.max()), "ok": ok}
