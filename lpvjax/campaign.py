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
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import equinox as eqx
import numpy as np

from .data import MAX_COULOMBIC_EFFICIENCY, ROLES, Test, _make_csv_test
from ._io import EXCERPT_CHARS, atomic_write_text, excerpt, read_text
from .errors import DataError, DataWarning
from .ocv import OCVTable, check_ocv_values, make_ocv_table

TEST_COLUMNS = ("time_s", "current_a", "voltage_v")
#: Columns of a current-profile CSV (:func:`read_profile_csv`, ``lpvjax simulate``; DATA_FORMAT.md).
PROFILE_COLUMNS = ("time_s", "current_a")
#: Stands in for the voltage (V) of a profile without one (never written out).
_PLACEHOLDER_V = 3.0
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


#: Field separators :func:`read_csv_columns` recognises in a header line (comma is the format's).
_SEPARATORS = (",", ";", "\t")


def _split_header(first: str, required: Sequence[str]) -> tuple[str, list[str]]:
    """The separator and the header names (stripped, quotes removed) of a header line.

    The comma of ``DATA_FORMAT.md`` is tried first; a semicolon or tab is used
    only when it, and not the comma, yields the required column names
    (European exports write ``time_s;current_a;voltage_v`` with decimal commas).
    """
    def names(sep: str) -> list[str]:
        return [h.strip().strip('"').strip("'").strip() for h in first.split(sep)]

    best = ",", names(",")
    for sep in _SEPARATORS:
        cand = names(sep)
        if all(c in cand for c in required):
            return sep, cand
        if sep == "," and any(c in cand for c in required):
            return sep, cand
    return best


def _looks_like_header(header: Sequence[str], required: Sequence[str]) -> bool:
    """Whether a header line is recognisably a CSV header for these columns (one name, or a near miss)."""
    return any(c in header or difflib.get_close_matches(c, header, n=1, cutoff=0.6) for c in required)


#: Characters of text parsed per block when reading a CSV (bounds the text held in memory at once).
_BLOCK_CHARS = 1 << 22
#: Files larger than this (bytes) report their reading progress (when a progress callback is given).
PROGRESS_BYTES = 20 * 2**20
#: Text encodings tried in order (UTF-8 with an optional byte-order mark first).
_ENCODINGS = ("utf-8-sig", "cp1252", "latin-1")


def read_csv_columns(
    path: Path,
    required: Sequence[str],
    optional: Sequence[str] = (),
    *,
    progress: Callable[[str], None] | None = None,
) -> dict[str, np.ndarray]:
    """Read the named numeric columns of a delimited text file with a header line.

    The file is decoded as UTF-8 (a byte-order mark is stripped) with a
    cp1252 / Latin-1 fallback.  The separator is the comma of
    ``DATA_FORMAT.md``; a header separated by semicolons (or tabs) is also
    recognised, and then a decimal comma in a cell (``3,346``) is read as a
    decimal point.  Extra columns are ignored.  Raises :class:`DataError`
    naming the file, column and line for a missing (or misspelt) header, a
    row whose number of fields differs from the header's (a decimal comma in
    a comma-separated file, a stray separator), a blank line inside the data,
    or a cell that is not a number.  Errors quote at most a short, printable
    excerpt of a line, and only of a file whose header names the expected
    columns.

    The file is parsed in blocks of about 4 MB of text, so memory stays near
    the size of the columns read (8 bytes per number) rather than many times
    the file; ``progress(message)``, when given, hears about files larger
    than :data:`PROGRESS_BYTES` every tenth of the file.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise DataError(f"{path}: CSV file not found.") from None
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a CSV file.")
    for enc in _ENCODINGS:
        try:
            return _read_columns(path, enc, required, optional, progress if size > PROGRESS_BYTES else None, size)
        except UnicodeDecodeError:
            continue  # pragma: no cover - Latin-1 decodes any byte, so the loop always returns
        except PermissionError:
            raise DataError(f"{path}: CSV file cannot be read (permission denied).") from None
    raise DataError(f"{path}: cannot be decoded as UTF-8, cp1252 or Latin-1; save it as UTF-8.")  # pragma: no cover


def _nul_error(path: Path, line: int) -> DataError:
    return DataError(
        f"{path}, line {line}: holds a NUL byte, so it is not a text CSV file (a binary file, or UTF-16 "
        "text: save it as UTF-8 CSV)."
    )


def _is_number(cell: str) -> bool:
    """Whether a cell is a plain ASCII decimal number (as numpy's loadtxt reads them; no '1_000')."""
    if not cell.isascii() or "_" in cell:
        return False
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _read_columns(path, enc, required, optional, progress, size) -> dict[str, np.ndarray]:
    with open(path, encoding=enc, errors="strict", newline=None) as fh:  # universal newlines: \n, \r\n, \r
        first = fh.readline()
        if enc != "utf-8-sig" and first.startswith("\u00ef\u00bb\u00bf"):  # a UTF-8 BOM on cp1252 text
            first = first[3:]
        if "\x00" in first:
            raise _nul_error(path, 1)
        header_line = first.rstrip("\n")
        if not header_line.strip():
            rest = fh.read(_BLOCK_CHARS)
            if "\x00" in rest:
                raise _nul_error(path, 1 + rest.count("\n", 0, rest.index("\x00")) + 1)
            if not rest.strip():
                raise DataError(f"{path}: file is empty; expected a header line {','.join(required)}.")
        sep, header = _split_header(header_line, required)
        if not _looks_like_header(header, required):
            raise DataError(
                f"{path}, line 1: is not a CSV header naming the columns {', '.join(required)} (none of them, "
                "nor a near miss, was found). Is it the right file? Its first line must be a header such as "
                f"{','.join(required)}."
            )
        for col in required:
            if col not in header:
                close = difflib.get_close_matches(col, header, n=1, cutoff=0.6)
                hint = f" (found {excerpt(close[0])}: rename it to '{col}')" if close else ""
                raise DataError(
                    f"{path}, line 1: required column '{col}' is missing{hint}. The header must contain "
                    f"{', '.join(required)}; it is: {excerpt(header_line.strip())}."
                )
        wanted = [c for c in (*required, *optional) if c in header]
        idx = {c: header.index(c) for c in wanted}
        parts: dict[str, list[np.ndarray]] = {c: [] for c in wanted}
        line_no, pending_blank, done, next_report = 1, None, len(first), 0.1
        while True:
            block = fh.readlines(_BLOCK_CHARS)
            if not block:
                break
            start = line_no + 1  # line number of block[0]
            line_no += len(block)
            done += sum(map(len, block))
            lines = [ln[:-1] if ln.endswith("\n") else ln for ln in block]
            del block
            nul = next((k for k, ln in enumerate(lines) if "\x00" in ln), None)
            if nul is not None:
                raise _nul_error(path, start + nul)
            blank = [k for k, ln in enumerate(lines) if not ln.strip()]
            if pending_blank is not None and len(blank) < len(lines):
                raise DataError(f"{path}, line {pending_blank}: is empty inside the data; remove that line.")
            if blank:
                n_keep = len(lines)
                while n_keep and not lines[n_keep - 1].strip():
                    n_keep -= 1
                if blank[0] < n_keep:
                    raise DataError(f"{path}, line {start + blank[0]}: is empty inside the data; remove that line.")
                if pending_blank is None:
                    pending_blank = start + n_keep
                lines = lines[:n_keep]
            if lines:
                for c, col in _parse_block(path, lines, start, sep, header, idx).items():
                    parts[c].append(col)
            if progress is not None and done >= next_report * size:
                progress(f"reading {path.name}: {min(100.0, 100.0 * done / max(size, 1)):.0f} % "
                         f"({line_no - 1} data lines)")
                while next_report * size <= done:
                    next_report += 0.1
    if not parts[wanted[0]]:
        raise DataError(f"{path}: has a header but no data rows.")
    out = {}
    for c in wanted:  # one column at a time: the blocks are freed as the column is joined
        out[c] = np.concatenate(parts.pop(c))
    return out


def _parse_block(path, lines, start, sep, header, idx) -> dict[str, np.ndarray]:
    """The wanted columns of a block of non-blank data lines (``start`` = line number of the first)."""
    n_sep = len(header) - 1
    counts = np.fromiter((ln.count(sep) for ln in lines), dtype=np.int64, count=len(lines))
    for k in np.flatnonzero(counts != n_sep):
        ln = lines[k]
        fields = ln.split(sep)
        if len(fields) > len(header) and not any(f.strip() for f in fields[len(header):]):
            continue  # trailing separators only
        decimal = (
            " A decimal comma (write 3.346, not 3,346) or a stray separator would do this."
            if sep == "," and len(fields) > len(header)
            else ""
        )
        raise DataError(
            f"{path}, line {start + k}: has {len(fields)} fields, but the header has {len(header)} "
            f"({excerpt(ln.strip())}).{decimal} Fix or remove that line."
        )
    cols = list(idx.values())
    if sep == ",":
        try:
            arr = np.loadtxt(lines, delimiter=",", usecols=cols, dtype=np.float64, ndmin=2, comments=None)
        except ValueError:
            pass  # find the cell below
        else:
            return {c: np.ascontiguousarray(arr[:, j]) for j, c in enumerate(idx)}
    rows = [ln.split(sep) for ln in lines]
    out = {}
    for c, j in idx.items():
        cells = [r[j] for r in rows]
        if sep != ",":
            cells = [_decimal_comma(x) for x in cells]
        for k, cell in enumerate(cells):
            if not _is_number(cell):
                raise DataError(
                    f"{path}, column '{c}', line {start + k}: {excerpt(cell.strip())} is not a number. "
                    "Fix that cell (use '.' as decimal separator, no units in cells)."
                )
        out[c] = np.array([float(x) for x in cells], dtype=np.float64)
    return out


def _decimal_comma(cell: str) -> str:
    """A cell of a semicolon/tab-separated file with its decimal comma made a point ('3,346' -> '3.346')."""
    return cell.replace(",", ".") if cell.count(",") == 1 and "." not in cell else cell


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
    if grid.size < 2:
        raise DataError(f"{path}: the OCV table needs at least 2 SoC points, it has {grid.size}.")
    lines = np.zeros(table.shape, dtype=np.int64)
    lines[ti, zi] = np.arange(z.size) + 2
    check_ocv_values(grid, temps, table, source=str(path), lines=lines)
    return make_ocv_table(grid, temps, table)


def write_ocv_csv(table: OCVTable, path: Path) -> None:
    """Write ``table`` as an ``ocv.csv`` (one row per SoC x temperature point), atomically."""
    s, t, v = (np.asarray(x) for x in (table.soc, table.temperature_c, table.ocv_v))
    lines = [",".join(OCV_COLUMNS)]
    for a, temp in enumerate(t):
        lines += [f"{_fmt(z)},{_fmt(temp)},{_fmt(v[a, b])}" for b, z in enumerate(s)]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_test_csv(
    path: Path, *, progress: Callable[[str], None] | None = None, _where: str | None = None, **scalars
) -> Test:
    """Read one test CSV into a validated :class:`Test` (``scalars`` as for ``make_test``; ``progress``
    as for :func:`read_csv_columns`)."""
    cols = read_csv_columns(path, TEST_COLUMNS, optional=("temperature_c",), progress=progress)
    return _make_csv_test(
        cols["time_s"],
        cols["current_a"],
        cols["voltage_v"],
        measured_temperature_c=cols.get("temperature_c"),
        source=str(path),
        where=_where,
        **scalars,
    )


def read_profile_csv(
    path: str | os.PathLike,
    *,
    temperature_c: float | None,
    initial_soc: float,
    capacity_ah: float,
    coulombic_efficiency: float = 1.0,
) -> tuple[Test, bool]:
    """Read a current-profile CSV (``time_s,current_a`` and optionally ``voltage_v``, ``temperature_c``).

    What ``lpvjax simulate PROFILE.csv`` reads: a profile to simulate, with or without a
    measured voltage to compare with.

    Args:
        path: the CSV file.
        temperature_c: the soak temperature (degC); ``None`` takes the median of the file's
            ``temperature_c`` column.
        initial_soc: SoC at the first sample (fraction, 0..1).
        capacity_ah: the cell's capacity (Ah).
        coulombic_efficiency: charge efficiency (fraction).

    Returns:
        ``(test, has_voltage)``: a validated :class:`~lpvjax.data.Test` of role ``validate`` (its
        ``voltage_v`` is a placeholder when the file has none) and whether ``voltage_v`` was measured.

    Raises:
        DataError: a missing file or column, a malformed value (naming the line), or no
            temperature (neither ``temperature_c`` nor a ``temperature_c`` column).
    """
    path = Path(path)
    cols = read_csv_columns(path, PROFILE_COLUMNS, optional=("voltage_v", "temperature_c"))
    measured_t = cols.get("temperature_c")
    if temperature_c is None:
        if measured_t is None:
            raise DataError(f"{path}: give --temperature (degC) for the profile, or --use-measured-temperature "
                            "with a 'temperature_c' column in the CSV.")
        temperature_c = float(np.median(measured_t))
    has_v = "voltage_v" in cols
    test = _make_csv_test(
        cols["time_s"], cols["current_a"], cols["voltage_v"] if has_v else np.full_like(cols["time_s"], _PLACEHOLDER_V),
        temperature_c=temperature_c, initial_soc=initial_soc, capacity_ah=capacity_ah,
        coulombic_efficiency=coulombic_efficiency, role="validate", measured_temperature_c=measured_t,
        source=str(path),
    )
    return test, has_v


def write_simulation_csv(
    path: str | os.PathLike, test: Test, sim, *, measured: bool, measured_temperature: bool = False
) -> None:
    """Write a simulation of ``test`` as CSV, atomically (what ``lpvjax simulate -o`` writes).

    Columns: ``time_s`` (s), ``current_a`` (A), ``voltage_v`` (simulated, V), ``overvoltage_v``
    (V), ``soc`` (fraction); with ``measured`` also ``measured_voltage_v`` and ``error_v``
    (simulated minus measured, V); with ``measured_temperature`` also ``temperature_c`` (degC).
    Values are written with 10 significant digits; the folder is created if needed.

    Args:
        path: the output CSV file.
        test: the simulated test.
        sim: its :class:`~lpvjax.simulate.Simulation` (:func:`lpvjax.simulate.simulate`).
        measured: whether ``test.voltage_v`` is a measurement (add the comparison columns).
        measured_temperature: whether the simulation followed the measured temperature.
    """
    path = Path(path)
    v = np.asarray(sim.voltage_v)
    cols = {"time_s": test.time_s, "current_a": test.current_a, "voltage_v": v,
            "overvoltage_v": np.asarray(sim.overvoltage_v), "soc": sim.soc}
    if measured:
        cols.update(measured_voltage_v=test.voltage_v, error_v=v - test.voltage_v)
    if measured_temperature:
        cols["temperature_c"] = sim.temperature_c
    body = "\n".join(",".join(format(float(x), ".10g") for x in row) for row in zip(*cols.values()))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, ",".join(cols) + "\n" + body + "\n")


def write_test_csv(test: Test, path: Path) -> None:
    """Write ``test`` as a test CSV (17 significant digits, so it reads back exactly), atomically."""
    cols = [test.time_s, test.current_a, test.voltage_v]
    names = list(TEST_COLUMNS)
    if test.measured_temperature_c is not None:
        cols.append(test.measured_temperature_c)
        names.append("temperature_c")
    body = "\n".join(",".join(_fmt(x) for x in row) for row in zip(*cols))
    atomic_write_text(path, ",".join(names) + "\n" + body + "\n")


# --------------------------------------------------------------------------
# manifest


def _require(entry: dict, key: str, where: str):
    if key not in entry:
        raise DataError(f"{where}: required key '{key}' is missing. See DATA_FORMAT.md.")
    return entry[key]


#: Above this capacity (Ah) with a peak current below :data:`_MAH_C_RATE` C, capacity_ah looks like mAh.
_MAH_CAPACITY_AH = 100.0
_MAH_C_RATE = 0.05


def _json_excerpt(val) -> str:
    """A manifest value as short JSON text (JSON escapes control and non-ASCII characters)."""
    text = json.dumps(val)
    return text if len(text) <= EXCERPT_CHARS else text[:EXCERPT_CHARS] + "..."


def _number(entry: dict, key: str, where: str, default=None, *, ok, hint: str) -> float:
    """A numeric manifest value (not a boolean, finite, ``ok(value)``), else a DataError naming it."""
    if key not in entry:
        if default is None:
            raise DataError(f"{where}: required key '{key}' is missing. See DATA_FORMAT.md.")
        return float(default)
    val = entry[key]
    shown = _json_excerpt(val)
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        kind = "a boolean" if isinstance(val, bool) else ("a string" if isinstance(val, str) else "not a number")
        raise DataError(f"{where}: '{key}' is {shown}, {kind}; give {hint} (a JSON number, unquoted).")
    try:
        fval = float(val)
    except OverflowError:
        fval = float("inf")
    if not np.isfinite(fval) or not ok(fval):
        raise DataError(f"{where}: '{key}' = {shown} is invalid; give {hint}.")
    return fval


def _capacity_hint(x: float) -> str:
    return "the cell's capacity in Ah, a positive number" + (" (it is in Ah, not mAh)" if x > _MAH_CAPACITY_AH else "")


def _soc_hint(key: str):
    def hint(entry: dict) -> str:
        val = entry.get(key)
        pct = isinstance(val, (int, float)) and not isinstance(val, bool) and 1.0 < val <= 100.0
        return "a SoC fraction in [0, 1]" + (f" ({val:g} looks like a percentage: write {val / 100:g})" if pct else "")
    return hint


def _temperature_hint(entry: dict) -> str:
    val = entry.get("temperature_c")
    kelvin = isinstance(val, (int, float)) and not isinstance(val, bool) and 200.0 <= val < 400.0
    return "the soak temperature in degrees Celsius" + (
        f" ({val:g} looks like kelvin: write {val - 273.15:g})" if kelvin else "")


def _inside(folder: Path, name, where: str, key: str, allow_outside: bool) -> Path:
    """The file a manifest entry names, checked to lie inside the campaign folder after symlinks."""
    if not isinstance(name, str) or not name.strip():
        raise DataError(f"{where}: '{key}' must be a file name (a non-empty string), not {_json_excerpt(name)}.")
    if "\x00" in name:
        raise DataError(f"{where}: '{key}' {_json_excerpt(name)} holds a NUL character; give a plain file name.")
    path = folder / name
    try:
        resolved = path.resolve()
        root = folder.resolve()
        exists, regular = path.exists(), resolved.is_file()
    except (OSError, RuntimeError) as e:  # too long a name, a symlink loop ...
        raise DataError(f"{where}: '{key}' {_json_excerpt(name)} cannot be used as a file name ({e.strerror or e}).") from None
    if not allow_outside and not resolved.is_relative_to(root):
        raise DataError(
            f"{where}: '{key}' names {excerpt(name)}, which resolves to {excerpt(str(resolved), 120)}, outside "
            f"the campaign folder {excerpt(str(root), 120)}. Every file a campaign names must lie inside its "
            "folder: copy the file in and name it by a relative path, or allow files outside explicitly "
            "(load_campaign(..., allow_outside=True), or --allow-outside on the command line)."
        )
    if not exists:
        raise DataError(f"{where}: file {path} does not exist. Fix the '{key}' entry or add the file.")
    if not regular:
        raise DataError(f"{where}: {path} is not a regular file. Fix the '{key}' entry.")
    return path


def load_campaign(
    path: str | os.PathLike, *, allow_outside: bool = False, progress: Callable[[str], None] | None = None
) -> Campaign:
    """Read a campaign folder (or its ``campaign.json``) into a :class:`Campaign`.

    Every test is validated (see :func:`~lpvjax.data.make_test`); a missing
    file, unknown role, missing or non-numeric key (booleans included), a
    duplicated dataset entry or an implausible OCV table is a
    :class:`DataError` that names it.  The files the manifest names must lie
    inside the campaign folder after resolving symlinks (``..`` and absolute
    paths that leave it are refused) unless ``allow_outside`` is True.
    ``progress(message)``, when given, hears how the reading of large CSV
    files (over :data:`PROGRESS_BYTES`) advances.
    """
    path = Path(path)
    folder = path.parent if path.suffix == ".json" else path
    manifest = path if path.suffix == ".json" else path / "campaign.json"
    if not manifest.is_file():
        raise DataError(
            f"{manifest}: not found. A campaign folder holds a campaign.json manifest (DATA_FORMAT.md)."
        )
    text, _ = read_text(manifest, "manifest")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"{manifest}, line {e.lineno}: invalid JSON ({e.msg}).") from None
    except RecursionError:
        raise DataError(f"{manifest}: JSON nested too deeply to be a campaign manifest.") from None
    if not isinstance(meta, dict):
        raise DataError(f"{manifest}: the manifest must be a JSON object.")
    where_m = str(manifest)
    cap = _number(meta, "capacity_ah", where_m, ok=lambda x: x > 0, hint=_capacity_hint(1.0))
    eta = _number(meta, "coulombic_efficiency", where_m, 1.0, ok=lambda x: 0 < x <= MAX_COULOMBIC_EFFICIENCY,
                  hint=f"a charging efficiency in (0, {MAX_COULOMBIC_EFFICIENCY:g}]")
    datasets = _require(meta, "datasets", where_m)
    if not isinstance(datasets, list) or not datasets:
        raise DataError(f"{manifest}: 'datasets' must be a non-empty list of dataset entries.")
    ocv = None
    if meta.get("ocv"):
        ocv_path = _inside(folder, meta["ocv"], where_m, "ocv", allow_outside)
        ocv = read_ocv_csv(ocv_path)
    tests, seen = [], {}
    for k, d in enumerate(datasets):
        where = f"{manifest}, datasets[{k}]"
        if not isinstance(d, dict):
            raise DataError(f"{where}: each dataset entry must be a JSON object.")
        file = _require(d, "file", where)
        csv = _inside(folder, file, where, "file", allow_outside)
        where = f"{where} ({file})"
        real = csv.resolve()
        if real in seen:
            raise DataError(
                f"{where}: names the same file as datasets[{seen[real]}]; the test would be counted twice. "
                "Remove the duplicated entry."
            )
        seen[real] = k
        role = d.get("role", "fit")
        if role not in ROLES:
            raise DataError(f"{where}: unknown role {excerpt(str(role))}; use one of {', '.join(ROLES)}.")
        scalars = dict(
            temperature_c=_number(d, "temperature_c", where, ok=lambda x: -100.0 < x < 200.0,
                                  hint=_temperature_hint(d)),
            initial_soc=_number(d, "initial_soc", where, ok=lambda x: 0.0 <= x <= 1.0, hint=_soc_hint("initial_soc")(d)),
            capacity_ah=_number(d, "capacity_ah", where, cap, ok=lambda x: x > 0, hint=_capacity_hint(1.0)),
            coulombic_efficiency=_number(d, "coulombic_efficiency", where, eta,
                                         ok=lambda x: 0 < x <= MAX_COULOMBIC_EFFICIENCY,
                                         hint=f"a charging efficiency in (0, {MAX_COULOMBIC_EFFICIENCY:g}]"),
        )
        extra = tuple((key, json.dumps(val)) for key, val in d.items() if key not in _DATASET_KEYS)
        test = read_test_csv(csv, role=role, extra=extra, progress=progress, _where=where, **scalars)
        peak = float(np.max(np.abs(test.current_a)))
        if test.capacity_ah > _MAH_CAPACITY_AH and peak < _MAH_C_RATE * test.capacity_ah:
            own = "capacity_ah" in d
            warnings.warn(
                f"{where if own else where_m}: capacity_ah = {test.capacity_ah:g} Ah, but the peak current of "
                f"{file} is {peak:.4g} A = {peak / test.capacity_ah:.2g}C; the capacity looks like mAh. Divide "
                "it by 1000 if so.",
                DataWarning,
                stacklevel=2,
            )
        tests.append(test)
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
    atomic_write_text(folder / "campaign.json", json.dumps(meta, indent=1) + "\n")
    return folder
