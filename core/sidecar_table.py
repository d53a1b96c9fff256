"""Reading sidecar CSV tables: header detection, column names in their common spellings, units.

Every error names the file and, where one row is at fault, its line, so the user can fix the
export. Columns are matched on a normalised key: lower case, letters and digits only, with a
unit in parentheses or brackets (`accelerometerAccelerationX(G)`) kept aside as a hint.
"""
from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SidecarError

#: Seconds per unit for timestamps.
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: Plausible sample intervals: 2 kHz down to 5 Hz.
_MIN_DT_S, _MAX_DT_S = 5e-4, 0.2
STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass
class Table:
    """A CSV file's header, its data rows as strings and the 1-based file line (or record) of each row."""

    path: str
    header: list[str]
    rows: list[list[str]]
    lines: list[int]
    row_word: str = "line"  # "record" for tables built from JSON

    def column_keys(self) -> list[tuple[str, str]]:
        """(normalised key, unit hint) of every header cell."""
        return [normalise_name(h) for h in self.header]

    def floats(self, index: int, what: str, allow_empty: bool = False) -> np.ndarray:
        """Column `index` as float64; a missing, empty (unless allowed), non-numeric or NaN cell is an error."""
        out = np.empty(len(self.rows))
        for k, (row, line) in enumerate(zip(self.rows, self.lines)):
            cell = row[index].strip() if index < len(row) else None
            if cell is None:
                raise SidecarError(f"{self.path}, {self.row_word} {line}: the row has {len(row)} values, "
                                   f"{what} ({self.header[index]!r}) is missing")
            if cell == "" and allow_empty:
                out[k] = np.nan
                continue
            try:
                value = float(cell)
            except ValueError:
                raise SidecarError(f"{self.path}, {self.row_word} {line}: {what} ({self.header[index]!r}) "
                                   f"is {cell!r}, not a number") from None
            if not np.isfinite(value):
                raise SidecarError(f"{self.path}, {self.row_word} {line}: {what} ({self.header[index]!r}) is {cell}")
            out[k] = value
        return out


def normalise_name(name: str) -> tuple[str, str]:
    """('accelerometeraccelerationx', 'g') from 'accelerometerAccelerationX(G)'."""
    hint = ""
    m = re.search(r"[\(\[]([^\)\]]*)[\)\]]", name)
    if m:
        hint = m.group(1).strip().lower().replace(" ", "")
        name = name[: m.start()] + name[m.end():]
    return re.sub(r"[^a-z0-9]", "", name.lower()), hint


def read_table(path: str | Path) -> Table:
    """Parse a CSV with a header row (comma, semicolon or tab separated; blank and # lines skipped)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SidecarError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SidecarError(f"{path}: cannot read it as text ({exc})") from None
    numbered = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise SidecarError(f"{path}: the file is empty")
    first = numbered[0][1]
    delimiter = max((",", ";", "\t"), key=first.count)
    if first.count(delimiter) == 0:
        raise SidecarError(f"{path}, line {numbered[0][0]}: no comma, semicolon or tab separated header")
    parsed = list(csv.reader([ln for _, ln in numbered], delimiter=delimiter, skipinitialspace=True))
    header = [h.strip() for h in parsed[0]]
    if all(_is_number(h) for h in header if h):
        raise SidecarError(f"{path}, line {numbered[0][0]}: the first row holds numbers; a header row naming "
                           f"the columns is required")
    if len(parsed) < 2:
        raise SidecarError(f"{path}: the file has a header but no data rows")
    return Table(str(path), header, parsed[1:], [n for n, _ in numbered[1:]])


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def find_column(table: Table, keys: set[str], what: str, required: bool = True,
                contains: tuple[str, ...] = (), excludes: tuple[str, ...] = ()) -> int | None:
    """Index of the first column whose key is in `keys` (else contains one of `contains` and none of `excludes`)."""
    names = table.column_keys()
    for i, (key, _) in enumerate(names):
        if key in keys:
            return i
    for i, (key, _) in enumerate(names):
        if contains and any(c in key for c in contains) and not any(e in key for e in excludes):
            return i
    if required:
        raise SidecarError(f"{table.path}: no {what} column (looked for {', '.join(sorted(keys)[:8])}, ...; "
                           f"the header has {', '.join(table.header)})")
    return None


def find_vector(table: Table, bases: set[str], what: str, required: bool = True,
                contains: tuple[str, ...] = (), excludes: tuple[str, ...] = ()) -> list[int] | None:
    """Indices of the x, y, z columns of a vector named `<base>x`, `<base>_y`, ... (any base in `bases`)."""
    names = table.column_keys()
    for use_contains in (False, True):
        for base_key in sorted({k[:-1] for k, _ in names if k and k[-1] in "xyz"}):
            if use_contains:
                if not contains or not any(c in base_key for c in contains) or any(e in base_key for e in excludes):
                    continue
            elif base_key not in bases:
                continue
            idx = [next((i for i, (k, _) in enumerate(names) if k == base_key + axis), None) for axis in "xyz"]
            if all(i is not None for i in idx):
                return idx
    if required:
        raise SidecarError(f"{table.path}: no {what} x/y/z columns (the header has {', '.join(table.header)})")
    return None


def parse_column(text: str) -> tuple[str, list[str]]:
    """('accel', ['ax', 'ay', 'az']) from 'accel=ax,ay,az': one role of a log's `columns`."""
    role, sep, names = text.partition("=")
    if not sep or not role.strip() or not names.strip():
        raise SidecarError(f"{text.strip()!r} is not ROLE=NAME[,NAME...] (e.g. accel=ax,ay,az)")
    return role.strip().lower(), [n.strip() for n in names.split(",")]


def parse_columns(items: list[str]) -> dict[str, list[str]]:
    """A log's `columns` from its roles (each 'ROLE=NAME[,NAME...]'); a role given twice is an error."""
    pairs = [parse_column(item) for item in items]
    roles = [role for role, _ in pairs]
    twice = sorted({r for r in roles if roles.count(r) > 1})
    if twice:
        raise SidecarError(f"column role {', '.join(twice)} given twice")
    return dict(pairs)


def given_columns(table: Table, columns: dict | None, role: str, count: int) -> list[int] | None:
    """Indices of the `count` columns the user named for `role` (`columns[role]`: a name or a list of names,
    matched as written or in the normalised spelling), or None when the role was not given."""
    names = (columns or {}).get(role)
    if names is None:
        return None
    names = [names] if isinstance(names, str) else list(names)
    if len(names) != count:
        raise SidecarError(f"{table.path}: the {role} column{'s' if count > 1 else ''} given as "
                           f"{', '.join(names) or 'nothing'}: name {count} column{'s' if count > 1 else ''}")
    keys = [k for k, _ in table.column_keys()]
    out = []
    for name in names:
        exact = [i for i, h in enumerate(table.header) if h == name.strip()]
        loose = [i for i, k in enumerate(keys) if k == normalise_name(name)[0]]
        found = exact or loose
        if not found:
            raise SidecarError(f"{table.path}: no column {name!r} (given for {role}; the header has "
                               f"{', '.join(table.header)})")
        out.append(found[0])
    if len(set(out)) < len(out):
        raise SidecarError(f"{table.path}: the {role} columns given as {', '.join(names)} name one column twice")
    return out


def check_column_roles(path, columns: dict | None, roles: tuple[str, ...]) -> None:
    """A column role the loader does not know is an error, not silently ignored."""
    unknown = sorted(set(columns or {}) - set(roles))
    if unknown:
        raise SidecarError(f"{path}: unknown column role{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                           f"(this file takes {', '.join(roles)})")


def unit_hint(table: Table, index: int) -> str:
    """The unit a header cell names: in parentheses, or a time suffix such as `timestamp_ns`."""
    key, hint = normalise_name(table.header[index])
    if hint:
        return hint
    for suffix in ("ns", "us", "ms"):
        if key.endswith(suffix) and len(key) > len(suffix):
            return suffix
    return ""


def seconds_per_time_unit(timestamps: np.ndarray, path: str, unit: str | None = None) -> float:
    """Seconds per timestamp unit: `unit` if given ('s', 'ms', 'us', 'ns'), else from the median interval."""
    if unit:
        unit = {"sec": "s", "seconds": "s", "µs": "us", "usec": "us", "msec": "ms", "nsec": "ns"}.get(unit, unit)
        if unit not in TIME_UNITS:
            raise SidecarError(f"{path}: unknown time unit {unit!r} (use one of {', '.join(TIME_UNITS)})")
        return TIME_UNITS[unit]
    dt = np.diff(timestamps)
    dt = dt[dt > 0]
    if not len(dt):
        raise SidecarError(f"{path}: cannot tell the time unit: all timestamps are equal")
    median = float(np.median(dt))
    for name, factor in TIME_UNITS.items():
        if _MIN_DT_S <= median * factor <= _MAX_DT_S:
            return factor
    raise SidecarError(f"{path}: the median timestamp step ({median:g}) fits no unit (s, ms, us, ns) for a "
                       f"5 Hz - 2 kHz sensor; name the unit explicitly")


def check_timestamps(timestamps_s: np.ndarray, table: Table, index: int) -> None:
    """Timestamps must increase strictly: name the first line that goes back or repeats."""
    dt = np.diff(timestamps_s)
    bad = np.flatnonzero(dt <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        kind = "repeats" if dt[bad[0]] == 0 else "goes back in time from"
        raise SidecarError(f"{table.path}, {table.row_word} {table.lines[k]}: timestamp {table.rows[k][index].strip()} "
                           f"{kind} the previous row's ({table.row_word} {table.lines[k - 1]}); timestamps must "
                           f"increase")
