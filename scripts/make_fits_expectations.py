#!/usr/bin/env python3
"""Writes tests/data/expectations.json: what astropy sees in each real FITS fixture.

Run from the repository root with the fixture venv (see tests/data/README.md):
    .venv/bin/python scripts/make_fits_expectations.py

For every file the image HDU is the first one with data (NAXIS > 0, every axis > 0; a
tile-compressed image counts), as satd's reader chooses. Pixels are read with scaling disabled so
the mask is computed on the raw stored integers (BLANK) and NaNs; physical values are then
raw * BSCALE + BZERO in float64. Statistics are over valid physical pixels, and row 0 is the first
row stored in the file (numpy's data[0], FITS y = 1). It also writes m13.fits.gz, a gzip copy of
m13.fits (mtime 0, so the bytes are reproducible) to exercise the .gz reader.
"""
import datetime
import gzip
import json
import pathlib
import warnings

import numpy as np
from astropy.io import fits
from astropy.time import Time

DATA = pathlib.Path(__file__).resolve().parent.parent / "tests" / "data"
FILES = [
    "m13.fits", "m13_rice.fits", "m13_gzip.fits", "m13_plio.fits", "m13_hcomp.fits", "m13.fits.gz",
    "comp.fits", "scale.fits", "blank.fits", "fixed-1890.fits", "test0.fits", "a8280271.fits",
]
# Files satd must refuse, with what astropy makes of them.
REJECTS = ["random_groups.fits", "header_with_time.fits"]


def header_value(hdul, index, key):
    """The keyword from the image HDU, else from the primary header (satd inherits it too)."""
    for i in (index, 0):
        if key in hdul[i].header:
            v = hdul[i].header[key]
            return v if isinstance(v, (str, int, float, bool)) else str(v)
    return None


def expected_time(hdul, index):
    """DATE-OBS (+UT/TIME-OBS when it is a date only) as ISO UTC, parsed by datetime/astropy."""
    date = header_value(hdul, index, "DATE-BEG") or header_value(hdul, index, "DATE-OBS")
    if date is None:
        mjd = header_value(hdul, index, "MJD-OBS")
        return None if mjd is None else Time(mjd, format="mjd", scale="utc").isot
    if "/" in date:  # legacy DD/MM/YY, years 19YY
        date = datetime.datetime.strptime(date, "%d/%m/%y").strftime("%Y-%m-%d")
    if "T" not in date:
        tod = header_value(hdul, index, "UT") or header_value(hdul, index, "TIME-OBS")
        if tod:
            date = f"{date}T{tod}"
    return Time(date, format="isot" if "T" in date else "iso", scale="utc").isot


def describe(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scaled = fits.open(path)
        raw = fits.open(path, do_not_scale_image_data=True)
        index = next(i for i, h in enumerate(scaled) if h.is_image and h.data is not None and h.data.size > 0)
        hdu, rhdu = scaled[index], raw[index]
        data = np.asarray(rhdu.data)
        hdr = rhdu.header  # the scaled HDU drops BSCALE/BZERO once its data is read
        bscale, bzero = float(hdr.get("BSCALE", 1.0)), float(hdr.get("BZERO", 0.0))
        mask = np.zeros(data.shape, dtype=bool)
        blank = hdr.get("BLANK")
        if data.dtype.kind in "iu" and blank is not None:
            mask |= data == blank
        phys = data.astype(np.float64) * bscale + bzero
        mask |= ~np.isfinite(phys)
        # Cross-check against astropy's own scaling where both are defined.
        ref = np.asarray(hdu.data, dtype=np.float64)
        ok = ~mask & np.isfinite(ref)
        assert np.allclose(phys[ok], ref[ok], rtol=1e-6, atol=1e-6), path
        valid = phys[~mask]
        shape = data.shape
        planes = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
        first_plane = phys.reshape(-1, shape[-2], shape[-1])[0]
        out = {
            "hdu": index,
            "width": int(shape[-1]),
            "height": int(shape[-2]),
            "n_frames": planes,
            "n_masked": int(mask.sum()),
            "min": float(valid.min()) if valid.size else None,
            "max": float(valid.max()) if valid.size else None,
            "mean": float(valid.mean()) if valid.size else None,
            "row0_first5": [float(v) for v in first_plane[0, :5]],
            "last_row_last5": [float(v) for v in first_plane[-1, -5:]],
            "DATE-OBS": header_value(scaled, index, "DATE-OBS"),
            "MJD-OBS": header_value(scaled, index, "MJD-OBS"),
            "OBJECT": header_value(scaled, index, "OBJECT"),
            "time_iso": expected_time(scaled, index),
        }
        scaled.close()
        raw.close()
        return out


def main():
    m13 = (DATA / "m13.fits").read_bytes()
    (DATA / "m13.fits.gz").write_bytes(gzip.compress(m13, compresslevel=9, mtime=0))
    result = {name: describe(DATA / name) for name in FILES}
    for name in REJECTS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with fits.open(DATA / name) as hdul:
                result[name] = {"reject": True, "astropy_hdu_types": [type(h).__name__ for h in hdul],
                                "SIMPLE": bool(hdul[0].header.get("SIMPLE")), "GROUPS": bool(hdul[0].header.get("GROUPS", False))}
    (DATA / "expectations.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(f"wrote {DATA / 'expectations.json'} ({len(result)} files)")


if __name__ == "__main__":
    main()
