"""Readers and writers for reflectance spectra and chart responses.

Formats:

- **Spectra CSV** — first column ``wavelength_nm`` (``wavelength`` is accepted, as colour-science
  writes it), then one column per sample named in the header; one row per wavelength.
- **CGATS.17 / X-Rite i1 exports** — ``BEGIN_DATA_FORMAT``…``END_DATA_FORMAT`` naming the fields,
  spectral fields ``SPECTRAL_NM380`` (also ``SPECTRAL_380``, ``NM380``), ``SAMPLE_NAME`` or
  ``SAMPLE_ID``, and the rows between ``BEGIN_DATA`` and ``END_DATA``.
- **Chart responses CSV** — first column ``patch``, then one column per camera band (``open.R`` …).

Spectra are resampled to silkjax's 400–700 nm / 5 nm grid by colour-science; a table whose
wavelengths do not cover 400–700 nm is refused (extrapolating a measurement is not measuring it).
Values above 2 are taken as percent and divided by 100 (``scale`` records it).
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from silkjax.colorimetry import WAVELENGTHS
from silkjax.io.errors import DataError, refuse_overwrite
from silkjax.io.text import read_text

__all__ = [
    "SpectraTable",
    "ResponsesTable",
    "read_spectra",
    "read_spectra_csv",
    "read_cgats",
    "read_responses_csv",
    "write_spectra_csv",
    "write_responses_csv",
    "match_patches",
    "check_reference",
    "check_responses",
    "KNOWN_BANDS",
]

KNOWN_BANDS = tuple(f"{s}.{c}" for s in ("open", "comb") for c in "RGB")
"""The band names silkjax knows: shot (``open``, ``comb``) dot channel, shot-major."""

REFLECTANCE_RANGE = (-0.05, 1.5)
"""Plausible reference reflectance factors (fluorescent or glossy patches reach a little over 1)."""

RESPONSE_RANGE = (-0.1, 3.0)
"""Plausible white-normalised chart responses (noise around 0 on dark patches, sheen above 1)."""


@dataclass(frozen=True)
class SpectraTable:
    """Named reflectance spectra on silkjax's grid: `names` (M), `values` ``(M, 61)``; `scale` is
    the factor applied on reading (0.01 for percent data); `path` the source."""

    names: tuple[str, ...]
    values: np.ndarray
    path: str
    scale: float = 1.0
    source_wavelengths: np.ndarray = field(default_factory=lambda: WAVELENGTHS.copy())


@dataclass(frozen=True)
class ResponsesTable:
    """Camera responses of named patches: `names` (M), `values` ``(M, B)``, `bands` (B)."""

    names: tuple[str, ...]
    values: np.ndarray
    bands: tuple[str, ...]
    path: str


def _csv_rows(path: str, text: str) -> list[tuple[int, list[str]]]:
    """The non-blank rows of a CSV text with their line numbers (1-based, as an editor shows).

    A file whose first row is one field holding semicolons (a spreadsheet's export in a
    decimal-comma locale) is refused as such: read as commas, its header is one odd name."""
    rows = []
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        for r in reader:
            if any(c.strip() for c in r):
                rows.append((reader.line_num, r))
    except csv.Error as e:
        raise DataError(path, f"not a valid CSV ({e})", line=reader.line_num) from None
    if rows and len(rows[0][1]) == 1 and ";" in rows[0][1][0]:
        raise DataError(
            path,
            "fields are separated by semicolons; silkjax reads comma-separated CSV with "
            "decimal points (export as 'CSV UTF-8 (comma delimited)', or replace ';' by ',' "
            "and decimal commas by points)",
            line=rows[0][0],
        )
    return rows


def _float(path, line: int, column: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        hint = ""
        try:
            float(text.strip().replace(",", ".", 1))
            hint = " (a decimal comma? write decimals with a point: 0.52, not 0,52)"
        except ValueError:
            pass
        raise DataError(
            path, f"column {column!r} = {text!r} is not a number{hint}", line=line
        ) from None
    if not math.isfinite(v):
        raise DataError(path, f"column {column!r} = {text!r} is not finite", line=line)
    return v


def _unique_names(path, names: list[str], what: str, line: int | None) -> None:
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if not n.strip():
            raise DataError(path, f"{what} {i + 1} has an empty name", line=line)
        if n in seen:
            raise DataError(path, f"duplicate {what} name {n!r}", line=line)
        seen[n] = i


def _resample(path, wl: np.ndarray, values: np.ndarray, names) -> tuple[np.ndarray, float]:
    """values (M, n_wl) on wl -> (M, 61); percent detection."""
    if wl.size < 2 or np.any(np.diff(wl) <= 0):
        raise DataError(path, "wavelengths must be strictly increasing")
    if wl[0] > WAVELENGTHS[0] + 1e-6 or wl[-1] < WAVELENGTHS[-1] - 1e-6:
        raise DataError(
            path,
            f"wavelength range {wl[0]:g}–{wl[-1]:g} nm does not cover 400–700 nm; measure (or "
            "export) the full visible range",
        )
    scale = 1.0
    if values.size and np.nanmax(values) > 2.0:
        scale = 0.01
    values = values * scale
    if wl.size == 61 and np.allclose(wl, WAVELENGTHS):
        return values, scale
    import colour

    msds = colour.MultiSpectralDistributions(values.T, wl, labels=list(names))
    msds = msds.align(colour.SpectralShape(400, 700, 5))
    return np.ascontiguousarray(msds.values.T), scale


def read_spectra_csv(path: str | os.PathLike) -> SpectraTable:
    """Read a spectra CSV (``wavelength_nm`` then one column per sample). See the module
    docstring; raises :class:`DataError` naming the line and column of any problem."""
    path = os.fspath(path)
    rows = _csv_rows(path, read_text(path, "spectra CSV"))
    if not rows:
        raise DataError(path, "file is empty")
    hline, header = rows[0]
    header = [h.strip() for h in header]
    if header[0].lower() not in ("wavelength_nm", "wavelength", "nm"):
        try:  # wavelengths along the header: one sample per row (a transposed export)
            transposed = len(header) > 2 and all(300 <= float(h) <= 1000 for h in header[1:])
        except ValueError:
            transposed = False
        hint = (
            "; the header holds wavelengths, one sample per row: transpose it (one row per "
            "wavelength, one column per sample)"
            if transposed
            else ""
        )
        raise DataError(
            path, f"first column must be 'wavelength_nm', got {header[0]!r}{hint}", line=hline
        )
    names = header[1:]
    if not names:
        raise DataError(path, "no sample columns after 'wavelength_nm'", line=hline)
    _unique_names(path, names, "sample", hline)
    wl, vals = [], []
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise DataError(path, f"expected {len(header)} columns, got {len(r)}", line=line)
        wl.append(_float(path, line, header[0], r[0]))
        vals.append([_float(path, line, h, c) for h, c in zip(names, r[1:])])
    wl_a = np.asarray(wl, float)
    v = np.asarray(vals, float).T
    values, scale = _resample(path, wl_a, v, names)
    return SpectraTable(tuple(names), values, path, scale, wl_a)


_SPECTRAL_FIELD = re.compile(r"^(?:SPECTRAL_NM_?|SPECTRAL_|NM_?)(\d{3})$", re.IGNORECASE)


def _cgats_tokens(text: str) -> list[str]:
    return [
        t[1:-1] if len(t) >= 2 and t[0] == t[-1] == '"' else t
        for t in re.findall(r'"[^"]*"|\S+', text)
    ]


def _count(path, line: int, keyword: str, text: str) -> int:
    """The count a CGATS ``NUMBER_OF_FIELDS 36`` / ``NUMBER_OF_SETS 24`` line declares."""
    toks = _cgats_tokens(text)[1:]
    v = _float(path, line, keyword, toks[0]) if len(toks) == 1 else math.nan
    if not (v >= 0 and v == int(v)):
        raise DataError(
            path, f"{keyword}: expected one whole number, got {' '.join(toks)!r}", line=line
        )
    return int(v)


def read_cgats(path: str | os.PathLike) -> SpectraTable:
    """Read spectral data from a CGATS.17 file (X-Rite i1Profiler / i1Pro exports, ArgyllCMS)."""
    path = os.fspath(path)
    lines = read_text(path, "CGATS file").splitlines()
    fields: list[str] = []
    data: list[tuple[int, list[str]]] = []
    declared_fields = declared_sets = None
    state = "header"
    fmt_line = None
    for i, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        up = s.split()[0].upper()
        if state == "header":
            if up == "BEGIN_DATA_FORMAT":
                state, fmt_line = "format", i
                fields += _cgats_tokens(s)[1:]
            elif up == "BEGIN_DATA":
                state = "data"
            elif up in ("NUMBER_OF_FIELDS", "NUMBER_OF_SETS"):
                n = _count(path, i, up, s)
                if up == "NUMBER_OF_FIELDS":
                    declared_fields = n
                else:
                    declared_sets = n
        elif state == "format":
            toks = _cgats_tokens(s)
            if toks and toks[-1].upper() == "END_DATA_FORMAT":
                fields += toks[:-1]
                state = "header"
            else:
                fields += toks
        elif state == "data":
            if up == "END_DATA":
                state = "done"
                continue
            data.append((i, _cgats_tokens(s)))
    if not fields:
        raise DataError(path, "no BEGIN_DATA_FORMAT … END_DATA_FORMAT section: not a CGATS file?")
    if state in ("format", "data"):
        raise DataError(
            path,
            f"file ends inside the {'data format' if state == 'format' else 'data'} section (missing END_{'DATA_FORMAT' if state == 'format' else 'DATA'})",
        )
    if declared_fields is not None and declared_fields != len(fields):
        raise DataError(
            path,
            f"NUMBER_OF_FIELDS says {declared_fields} but the data format lists {len(fields)}",
            line=fmt_line,
        )
    if declared_sets is not None and declared_sets != len(data):
        raise DataError(
            path, f"NUMBER_OF_SETS says {declared_sets} but there are {len(data)} data rows"
        )
    spectral = [
        (j, float(m.group(1))) for j, f in enumerate(fields) if (m := _SPECTRAL_FIELD.match(f))
    ]
    if not spectral:
        raise DataError(
            path, "no spectral fields (SPECTRAL_NM380 …) in the data format", line=fmt_line
        )
    upper = [f.upper() for f in fields]
    name_col = (
        upper.index("SAMPLE_NAME")
        if "SAMPLE_NAME" in upper
        else (upper.index("SAMPLE_ID") if "SAMPLE_ID" in upper else None)
    )
    names, vals = [], []
    for line, toks in data:
        if len(toks) != len(fields):
            raise DataError(path, f"expected {len(fields)} fields, got {len(toks)}", line=line)
        names.append(toks[name_col] if name_col is not None else str(len(names) + 1))
        vals.append([_float(path, line, fields[j], toks[j]) for j, _ in spectral])
    if not data:
        raise DataError(path, "no data rows between BEGIN_DATA and END_DATA")
    _unique_names(path, names, "sample", None)
    wl = np.asarray([w for _, w in spectral])
    order = np.argsort(wl)
    values, scale = _resample(path, wl[order], np.asarray(vals)[:, order], names)
    return SpectraTable(tuple(names), values, path, scale, wl[order])


def read_spectra(path: str | os.PathLike) -> SpectraTable:
    """Read spectra from a CSV or a CGATS file (chosen by content: CGATS files hold a
    ``BEGIN_DATA_FORMAT`` line)."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as f:
            head = f.read(65536)
    except IsADirectoryError:
        raise DataError(p, "is a folder, expected a spectra CSV or CGATS file") from None
    except OSError as e:
        raise DataError(p, f"cannot read: {e.strerror}") from None
    return read_cgats(p) if b"BEGIN_DATA_FORMAT" in head.upper() else read_spectra_csv(p)


def read_responses_csv(
    path: str | os.PathLike, bands: tuple[str, ...] | list[str] | None = None
) -> ResponsesTable:
    """Read chart responses (``patch`` then one column per band).

    **Arguments:** `path`; `bands`, the expected band names in the order to return them
    (``None`` keeps the file's columns). Every expected band must be present; extra columns are
    an error too, since they usually mean the wrong camera configuration.
    """
    path = os.fspath(path)
    rows = _csv_rows(path, read_text(path, "chart responses CSV"))
    if not rows:
        raise DataError(path, "file is empty")
    hline, header = rows[0]
    header = [h.strip() for h in header]
    if header[0].lower() != "patch":
        raise DataError(path, f"first column must be 'patch', got {header[0]!r}", line=hline)
    cols = header[1:]
    _unique_names(path, cols, "band column", hline)
    if bands is not None:
        bands = tuple(bands)
        missing = [b for b in bands if b not in cols]
        extra = [c for c in cols if c not in bands]
        if missing or extra:
            msg = f"band columns {cols} do not match the expected bands {list(bands)}"
            if missing:
                msg += f"; missing {missing}"
            if extra:
                msg += f"; unexpected {extra}"
            raise DataError(path, msg, line=hline)
    else:
        bands = tuple(cols)
    unknown = [c for c in cols if c not in KNOWN_BANDS]
    if unknown:
        raise DataError(
            path,
            f"unknown band column(s) {unknown}; silkjax's bands are {', '.join(KNOWN_BANDS)}",
            line=hline,
        )
    idx = [cols.index(b) for b in bands]
    names, vals = [], []
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise DataError(path, f"expected {len(header)} columns, got {len(r)}", line=line)
        name = r[0].strip()
        if not name:
            raise DataError(path, "empty patch name", line=line)
        if name in names:
            raise DataError(path, f"duplicate patch name {name!r}", line=line)
        names.append(name)
        row = [_float(path, line, c, v) for c, v in zip(cols, r[1:])]
        vals.append([row[j] for j in idx])
    if not names:
        raise DataError(path, "no patch rows")
    return ResponsesTable(tuple(names), np.asarray(vals, float), bands, path)


def check_reference(reference: SpectraTable) -> None:
    """Check that chart reference spectra are plausible reflectance factors.

    After the reader's percent rule (a table whose largest value exceeds 2 is read as percent),
    every value must lie in ``REFLECTANCE_RANGE``; a table between 1.5 and 2 is ambiguous
    (neither fractions nor percent) and refused.

    **Raises:** :class:`DataError` naming the file, the sample and the wavelength.
    """
    v = reference.values
    lo, hi = REFLECTANCE_RANGE
    bad = (v < lo) | (v > hi)
    if not bad.any():
        return
    m, w = np.unravel_index(int(np.argmax(np.where(bad, np.abs(v - 0.5), -1.0))), v.shape)
    unit = "" if reference.scale == 1 else " (read as percent: values above 2 mean percent)"
    raise DataError(
        reference.path,
        f"sample {reference.names[m]!r} at {WAVELENGTHS[w]:g} nm = "
        f"{v[m, w] / reference.scale:g}{unit}: reference reflectances must be fractions "
        f"{lo:g}..{hi:g} or percent {100 * lo:g}..{100 * hi:g}",
    )


def check_responses(responses: ResponsesTable, *, live_columns: bool = True) -> None:
    """Check that chart responses are plausible white-normalised reflectance factors.

    Every value must lie in ``RESPONSE_RANGE`` (raw camera counts, percent or an overflowing
    value do not), and, with `live_columns`, no band may have one value for every patch (a dead
    or wrong column; a calibration needs every band to vary).

    **Raises:** :class:`DataError` naming the file, the patch and the band column.
    """
    v = responses.values
    lo, hi = RESPONSE_RANGE
    bad = (v < lo) | (v > hi)
    if bad.any():
        m, b = np.unravel_index(int(np.argmax(np.where(bad, np.abs(v - 0.5), -1.0))), v.shape)
        raise DataError(
            responses.path,
            f"patch {responses.names[m]!r}, column {responses.bands[b]!r} = {v[m, b]:g}: "
            f"responses must be white-normalised reflectance factors ({lo:g}..{hi:g}); "
            "subtract the dark frame and divide by the white reference's response",
        )
    for b, name in enumerate(responses.bands if live_columns else ()):
        col = v[:, b]
        if col.size and float(col.max() - col.min()) <= 1e-9 * max(1.0, float(np.abs(col).max())):
            raise DataError(
                responses.path,
                f"column {name!r} has the same value ({col[0]:g}) for every patch: a dead "
                "channel or a wrong column",
            )


def match_patches(
    responses: ResponsesTable, reference: SpectraTable
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Pair chart responses with reference spectra by patch name.

    Returns ``(names, responses (M, B), spectra (M, 61))`` in the responses' order. Every patch
    must appear in both files; a missing name is an error naming both files. Both tables are
    then checked with :func:`check_responses` and :func:`check_reference`.
    """

    ref = {n: i for i, n in enumerate(reference.names)}
    missing = [n for n in responses.names if n not in ref]
    unused = [n for n in reference.names if n not in set(responses.names)]
    if missing:
        fold = lambda n: " ".join(n.casefold().split())  # noqa: E731
        near = {fold(n): n for n in unused}
        close = [(m, near[fold(m)]) for m in missing if fold(m) in near]
        hint = (
            f"; names differ only in case or spacing, e.g. {close[0][0]!r} and {close[0][1]!r}: "
            "names must match exactly"
            if close
            else ""
        )
        raise DataError(
            responses.path,
            f"patches {missing[:8]}{' …' if len(missing) > 8 else ''} have no reference spectrum in "
            f"{reference.path}" + (f" (it has {unused[:8]} unmatched)" if unused else "") + hint,
        )
    if unused:
        raise DataError(
            reference.path,
            f"reference spectra {unused[:8]}{' …' if len(unused) > 8 else ''} have no camera "
            f"response in {responses.path}",
        )
    check_responses(responses)
    check_reference(reference)
    order = [ref[n] for n in responses.names]
    return responses.names, responses.values, reference.values[order]


def write_spectra_csv(path: str | os.PathLike, names, spectra, *, force: bool = False) -> None:
    """Write spectra ``(M, 61)`` as a spectra CSV (the layout :func:`read_spectra_csv` reads)."""
    path = os.fspath(path)
    refuse_overwrite(path, force)
    spectra = np.asarray(spectra, float)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["wavelength_nm", *names])
        for j, wl in enumerate(WAVELENGTHS):
            w.writerow([f"{wl:g}", *(f"{v:.6g}" for v in spectra[:, j])])
    os.replace(tmp, path)


def write_responses_csv(
    path: str | os.PathLike, names, responses, bands, *, force: bool = False
) -> None:
    """Write chart responses ``(M, B)`` (the layout :func:`read_responses_csv` reads)."""
    path = os.fspath(path)
    refuse_overwrite(path, force)
    responses = np.asarray(responses, float)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["patch", *bands])
        for n, row in zip(names, responses):
            w.writerow([n, *(f"{v:.8g}" for v in row)])
    os.replace(tmp, path)
