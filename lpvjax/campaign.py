"""Campaign folders (``DATA_FORMAT.md``): read, validate, write.

A campaign is one folder: ``campaign.json`` (manifest), an OCV table
(``ocv.csv``) and one CSV per test.  :func:`load_campaign` reads it into a
:class:`Campaign` of :class:`~lpvjax.data.Test` records and
:func:`save_campaign` writes one back; ``load(save(c))`` reproduces ``c``
exactly (floats are written with 17 significant digits).

Every error names the file, the column and the line (header = line 1).
"""

from __future__ import annotations

import difflib
import json
import os
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import numpy as np

from .data import ROLES, Test, make_test
from .errors import DataError
from .ocv import OCVTable, make_ocv_table

TEST_COLUMNS = ("time_s", "current_a", "voltage_v")
OCV_COLUMNS = ("soc", "temperature_c", "ocv_v")
_DATASET_KEYS = ("file", "temperature_c", "initial_soc", "role", "capacity_ah", "coulombic_efficiency")


class Campaign(eqx.Module):
    """Everything measured on one cell type: manifest data, OCV table, tests.

    Attributes:
        cell: description of the cell.
        capacity_ah: nominal capacity (Ah); a test may carry its own.
        coulombic_efficiency: default charging efficiency.
        ocv: the OCV table, or None when the manifest names none.
        tests: the tests, in manifest order.
        source, license: free text from the manifest.
        path: the folder it was read from ("" when built in memory).
        extra: other manifest keys as ``((key, json_text), ...)``.
    """

    cell: str = eqx.field(static=True)
    capacity_ah: float
    coulombic_efficiency: float
    ocv: OCVTable | None
    tests: tuple[Test, ...]
    source: str = eqx.field(default="", static=True)
    license: str = eqx.field(default="", static=True)
    path: str = eqx.field(default="", static=True)
    extra: tuple[tuple[str, str], ...] = eqx.field(default=(), static=True)

    def select(self, role: str | None = None, temperature_c: float | None = None) -> tuple[Test, ...]:
        """The tests with the given role and/or soak temperature (degC)."""
        if role is not None and role not in ROLES:
            raise DataError(f"unknown role {role!r}; use one of {', '.join(ROLES)}.")
        return tuple(
            t
            for t in self.tests
            if (role is None or t.role == role)
            and (temperature_c is None or abs(t.temperature_c - temperature_c) < 1e-9)
        )

    @property
    def temperatures(self) -> tuple[float, ...]:
        """Sorted distinct soak temperatures (degC) of the tests."""
        return tuple(sorted({t.temperature_c for t in self.tests}))


# --------------------------------------------------------------------------
# CSV


def _fmt(x: float) -> str:
    return format(float(x), ".17g")


def read_csv_columns(path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Read the named numeric columns of a comma-separated file with a header line.

    Extra columns are ignored.  Raises :class:`DataError` naming the file,
    column and line for a missing (or misspelt) header, a row with too few
    fields, or a cell that is not a number.
    """
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DataError(f"{path}: file not found.") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError(f"{path}: file is empty; expected a header line {','.join(required)}.")
    header = [h.strip() for h in lines[0].split(",")]
    for col in required:
        if col not in header:
            close = difflib.get_close_matches(col, header, n=1, cutoff=0.6)
            hint = f" (found '{close[0]}': rename it to '{col}')" if close else ""
            raise DataError(
                f"{path}, line 1: required column '{col}' is missing{hint}. The header must contain "
                f"{', '.join(required)}; it is: {lines[0].strip()!r}."
            )
    wanted = [c for c in (*required, *optional) if c in header]
    idx = {c: header.index(c) for c in wanted}
    need = max(idx.values()) + 1
    rows = [ln.split(",") for ln in lines[1:]]
    if not rows:
        raise DataError(f"{path}: has a header but no data rows.")
    for k, r in enumerate(rows):
        if len(r) < need:
            raise DataError(
                f"{path}, line {k + 2}: has {len(r)} fields, expected at least {need} "
                f"(header has {len(header)}). Fix or remove that line."
            )
    out = {}
    for c, j in idx.items():
        cells = [r[j] for r in rows]
        try:
            out[c] = np.array(cells, dtype=np.float64)
        except ValueError:
            for k, cell in enumerate(cells):
                try:
                    float(cell)
                except ValueError:
                    raise DataError(
                        f"{path}, column '{c}', line {k + 2}: {cell.strip()!r} is not a number. "
                        "Fix that cell (use '.' as decimal separator, no units in cells)."
                    ) from None
            raise  # pragma: no cover - numpy and float() disagree
    return out


def read_ocv_csv(path: Path) -> OCVTable:
    """Read an ``ocv.csv`` (soc, temperature_c, ocv_v rows) into an :class:`OCVTable`."""
    cols = read_csv_columns(path, OCV_COLUMNS)
    for c in OCV_COLUMNS:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            raise DataError(f"{path}, column '{c}', line {bad[0] + 2}: value is not finite.")
    z, temp, v = cols["soc"], cols["temperature_c"], cols["ocv_v"]
    bad = np.flatnonzero((z < 0) | (z > 1))
    if bad.size:
        raise DataError(
            f"{path}, column 'soc', line {bad[0] + 2}: SoC {z[bad[0]]!r} is outside [0, 1]; "
            "give SoC as a fraction, not a percentage."
        )
    temps = np.unique(temp)
    grid = np.unique(z)
    table = np.full((temps.size, grid.size), np.nan)
    ti, zi = np.searchsorted(temps, temp), np.searchsorted(grid, z)
    dup = np.zeros_like(table, dtype=int)
    np.add.at(dup, (ti, zi), 1)
    if np.any(dup > 1):
        a, b = np.argwhere(dup > 1)[0]
        raise DataError(f"{path}: (soc {grid[b]:g}, temperature {temps[a]:g}) appears more than once.")
    table[ti, zi] = v
    if np.any(np.isnan(table)):
        a, b = np.argwhere(np.isnan(table))[0]
        raise DataError(
            f"{path}: no row for soc {grid[b]:g} at temperature {temps[a]:g} degC; every temperature "
            "must use the same SoC grid."
        )
    return make_ocv_table(grid, temps, table)


def write_ocv_csv(table: OCVTable, path: Path) -> None:
    s, t, v = (np.asarray(x) for x in (table.soc, table.temperature_c, table.ocv_v))
    lines = [",".join(OCV_COLUMNS)]
    for a, temp in enumerate(t):
        lines += [f"{_fmt(z)},{_fmt(temp)},{_fmt(v[a, b])}" for b, z in enumerate(s)]
    path.write_text("\n".join(lines) + "\n")


def read_test_csv(path: Path, **scalars) -> Test:
    """Read one test CSV into a validated :class:`Test` (``scalars`` as for ``make_test``)."""
    cols = read_csv_columns(path, TEST_COLUMNS, optional=("temperature_c",))
    return make_test(
        cols["time_s"],
        cols["current_a"],
        cols["voltage_v"],
        measured_temperature_c=cols.get("temperature_c"),
        source=str(path),
        _csv_rows=True,
        **scalars,
    )


def write_test_csv(test: Test, path: Path) -> None:
    cols = [test.time_s, test.current_a, test.voltage_v]
    names = list(TEST_COLUMNS)
    if test.measured_temperature_c is not None:
        cols.append(test.measured_temperature_c)
        names.append("temperature_c")
    body = "\n".join(",".join(_fmt(x) for x in row) for row in zip(*cols))
    path.write_text(",".join(names) + "\n" + body + "\n")


# --------------------------------------------------------------------------
# manifest


def _require(entry: dict, key: str, where: str):
    if key not in entry:
        raise DataError(f"{where}: required key '{key}' is missing. See DATA_FORMAT.md.")
    return entry[key]


def load_campaign(path: str | os.PathLike) -> Campaign:
    """Read a campaign folder (or its ``campaign.json``) into a :class:`Campaign`.

    Every test is validated (see :func:`~lpvjax.data.make_test`); a missing
    file, unknown role or missing key is a :class:`DataError` that names it.
    """
    path = Path(path)
    folder = path.parent if path.suffix == ".json" else path
    manifest = path if path.suffix == ".json" else path / "campaign.json"
    if not manifest.is_file():
        raise DataError(
            f"{manifest}: not found. A campaign folder holds a campaign.json manifest (DATA_FORMAT.md)."
        )
    try:
        meta = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{manifest}, line {e.lineno}: invalid JSON ({e.msg}).") from None
    if not isinstance(meta, dict):
        raise DataError(f"{manifest}: the manifest must be a JSON object.")
    cap = _require(meta, "capacity_ah", str(manifest))
    eta = meta.get("coulombic_efficiency", 1.0)
    datasets = _require(meta, "datasets", str(manifest))
    if not isinstance(datasets, list) or not datasets:
        raise DataError(f"{manifest}: 'datasets' must be a non-empty list of dataset entries.")
    ocv = None
    if meta.get("ocv"):
        ocv_path = folder / meta["ocv"]
        if not ocv_path.is_file():
            raise DataError(f"{manifest}: 'ocv' names {meta['ocv']!r}, but {ocv_path} does not exist.")
        ocv = read_ocv_csv(ocv_path)
    tests = []
    for k, d in enumerate(datasets):
        where = f"{manifest}, datasets[{k}]"
        if not isinstance(d, dict):
            raise DataError(f"{where}: each dataset entry must be a JSON object.")
        file = _require(d, "file", where)
        where = f"{where} ({file})"
        role = d.get("role", "fit")
        if role not in ROLES:
            raise DataError(f"{where}: unknown role {role!r}; use one of {', '.join(ROLES)}.")
        csv = folder / file
        if not csv.is_file():
            raise DataError(f"{where}: file {csv} does not exist. Fix the 'file' entry or add the file.")
        extra = tuple((key, json.dumps(val)) for key, val in d.items() if key not in _DATASET_KEYS)
        tests.append(
            read_test_csv(
                csv,
                temperature_c=_require(d, "temperature_c", where),
                initial_soc=_require(d, "initial_soc", where),
                capacity_ah=d.get("capacity_ah", cap),
                coulombic_efficiency=d.get("coulombic_efficiency", eta),
                role=role,
                extra=extra,
            )
        )
    known = ("cell", "capacity_ah", "coulombic_efficiency", "ocv", "source", "license", "datasets")
    return Campaign(
        cell=str(meta.get("cell", "")),
        capacity_ah=float(cap),
        coulombic_efficiency=float(eta),
        ocv=ocv,
        tests=tuple(tests),
        source=str(meta.get("source", "")),
        license=str(meta.get("license", "")),
        path=str(folder),
        extra=tuple((key, json.dumps(val)) for key, val in meta.items() if key not in known),
    )


def _file_names(tests: Sequence[Test]) -> list[str]:
    names, used = [], set()
    for k, t in enumerate(tests):
        base = Path(t.source).name if t.source.endswith(".csv") else f"test_{k:03d}.csv"
        name, j = base, 1
        while name in used:
            name = f"{Path(base).stem}_{j}.csv"
            j += 1
        used.add(name)
        names.append(name)
    return names


def save_campaign(campaign: Campaign, path: str | os.PathLike) -> Path:
    """Write ``campaign`` as a campaign folder at ``path`` (created); returns the folder.

    Floats are written with 17 significant digits, so loading the folder
    gives back the same numbers.
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    names = _file_names(campaign.tests)
    datasets = []
    for name, t in zip(names, campaign.tests):
        write_test_csv(t, folder / name)
        entry = {
            "file": name,
            "temperature_c": t.temperature_c,
            "initial_soc": t.initial_soc,
            "role": t.role,
            "capacity_ah": t.capacity_ah,
            "coulombic_efficiency": t.coulombic_efficiency,
        }
        entry.update({k: json.loads(v) for k, v in t.extra})
        datasets.append(entry)
    meta = {
        "cell": campaign.cell,
        "capacity_ah": campaign.capacity_ah,
        "coulombic_efficiency": campaign.coulombic_efficiency,
        "source": campaign.source,
        "license": campaign.license,
    }
    if campaign.ocv is not None:
        write_ocv_csv(campaign.ocv, folder / "ocv.csv")
        meta["ocv"] = "ocv.csv"
    meta.update({k: json.loads(v) for k, v in campaign.extra})
    meta["datasets"] = datasets
    (folder / "campaign.json").write_text(json.dumps(meta, indent=1) + "\n")
    return folder
