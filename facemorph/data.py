"""Real data that no one here wrote, fetched from PyPI at run time and cached (``DESIGN.md`` §9).

The cache is ``$FACEMORPH_CACHE`` or ``~/.cache/facemorph``. Nothing fetched here is committed.

- :func:`james`: menpo3d's textured face scan ``james.obj`` (6,393 vertices, mm) with its 68 landmarks
  ``james.ljson``.
- :func:`mean_face`: menpo3d's dense mean face ``template.ply`` (53,349 vertices with colours) with its 68
  landmarks ``template.ljson``. Its coordinates are some 10⁵ units across, i.e. micrometres: it is
  detected by size (:func:`facemorph.io.scans.infer_units`) and scaled to mm, with a warning.

Both come from the ``menpo3d`` 0.8.6 source archive, downloaded once with ``pip download --no-deps
--no-build-isolation menpo3d==0.8.6`` (the archive does not build here, so it is never installed) and read
with :mod:`tarfile`.

**Landmark order.** ``template.ljson`` follows the iBUG 68-point order (jaw 0–16, brows 17–26, nose 27–35,
eyes 36–47, mouth 48–67). ``james.ljson`` is older mark-up with the same 68 points in another group
order: chin 0–16, ``leye`` 17–22, ``reye`` 23–28, ``leyebrow`` 29–33, ``nose`` 34–42, ``reyebrow``
43–47, ``mouth`` 48–67. Matching the two by index pairs eyes with brows (a 68-landmark similarity RMS of
~32 mm instead of ~9 mm). :data:`JAMES_TO_IBUG68` maps James's index names to iBUG names group by group,
and :func:`james` applies it by default, so both data sets name their landmarks ``lm00 .. lm67`` in iBUG
order.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .errors import FacemorphError
from .io.landmarks import read_landmarks, rename
from .io.scans import Scan, read_scan

__all__ = [
    "cache_dir",
    "menpo3d_archive",
    "menpo3d_file",
    "james",
    "mean_face",
    "JAMES_TO_IBUG68",
    "MENPO3D_VERSION",
]

log = logging.getLogger(__name__)

MENPO3D_VERSION = "0.8.6"


def _james_to_ibug() -> dict[str, str]:
    groups = [  # (james start, iBUG start, length), group by group
        (0, 0, 17),  # chin -> jaw
        (17, 36, 6),  # leye -> left eye
        (23, 42, 6),  # reye -> right eye
        (29, 17, 5),  # leyebrow -> left eyebrow
        (34, 27, 9),  # nose -> nose
        (43, 22, 5),  # reyebrow -> right eyebrow
        (48, 48, 20),  # mouth -> mouth
    ]
    return {f"lm{a + k:02d}": f"lm{b + k:02d}" for a, b, n in groups for k in range(n)}


#: James's LJSON index names -> iBUG-68 index names (see the module notes).
JAMES_TO_IBUG68: dict[str, str] = _james_to_ibug()


def cache_dir() -> Path:
    """``$FACEMORPH_CACHE`` or ``~/.cache/facemorph`` (created)."""
    d = Path(os.environ.get("FACEMORPH_CACHE") or Path.home() / ".cache" / "facemorph")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _pip_download(requirement: str, pattern: str, options: list[str], what: str) -> Path:
    """Download ``requirement`` with this interpreter's pip into the cache (once) and return the file that
    matches ``pattern``; the move into the cache is atomic, so concurrent callers see a whole file or none.

    Raises:
        FacemorphError: pip failed (no network, no such version); the message carries pip's last lines.
    """
    found = sorted(cache_dir().glob(pattern))
    if found:
        return found[0]
    with tempfile.TemporaryDirectory(dir=cache_dir(), prefix=".download-") as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", *options, "--disable-pip-version-check",
               requirement, "-d", tmp]
        log.info("fetching %s", " ".join(cmd[3:]))
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        got = sorted(Path(tmp).glob(pattern))
        if proc.returncode != 0 or not got:
            tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
            raise FacemorphError(f"could not download {what} from PyPI (pip exit {proc.returncode}): {tail}")
        target = cache_dir() / got[0].name
        os.replace(got[0], target)
    return target


def menpo3d_archive(version: str = MENPO3D_VERSION) -> Path:
    """The ``menpo3d-<version>.tar.gz`` source archive, downloaded from PyPI into the cache once.

    Raises:
        FacemorphError: pip failed (no network, no such version); the message carries pip's last lines.
    """
    return _pip_download(f"menpo3d=={version}", f"menpo3d-{version}.tar.gz", ["--no-build-isolation"],
                         f"menpo3d=={version}")


def menpo3d_file(name: str, version: str = MENPO3D_VERSION) -> Path:
    """``menpo3d/data/<name>`` extracted from the archive into the cache (once); returns its path."""
    out_dir = cache_dir() / f"menpo3d-{version}-data"
    out = out_dir / name
    if out.exists():
        return out
    arc = menpo3d_archive(version)
    member = f"menpo3d-{version}/menpo3d/data/{name}"
    out_dir.mkdir(parents=True, exist_ok=True)
    with tarfile.open(arc, "r:gz") as tf:
        try:
            src = tf.extractfile(member)
        except KeyError:
            src = None
        if src is None:
            raise FacemorphError(f"{arc}: no member {member}")
        fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.")
        with os.fdopen(fd, "wb") as fh:
            shutil.copyfileobj(src, fh)
    os.chmod(tmp, 0o644)  # mkstemp makes it 0600
    os.replace(tmp, out)
    return out


def james(ibug: bool = True) -> tuple[Scan, dict[str, np.ndarray]]:
    """menpo3d's ``james.obj`` (mm) and its 68 landmarks.

    Args:
        ibug: rename the landmarks to iBUG-68 order (:data:`JAMES_TO_IBUG68`); otherwise the file's index
            names ``lm00 .. lm67``.
    """
    scan = read_scan(menpo3d_file("james.obj"), units="mm")
    lms = read_landmarks(menpo3d_file("james.ljson"))
    if ibug:
        lms = rename(lms, JAMES_TO_IBUG68)
        lms = {k: lms[k] for k in sorted(lms)}
    return scan, lms


def mean_face(units: str | None = "auto") -> tuple[Scan, dict[str, np.ndarray]]:
    """menpo3d's dense mean face ``template.ply`` and its 68 iBUG landmarks, both in mm.

    The file is in micrometres (a ~3·10⁵-unit bounding-box diagonal); with ``units="auto"`` that is
    detected and scaled by 10⁻³ with a :class:`~facemorph.io.scans.UnitsWarning`. The landmarks take the
    scan's scale.
    """
    scan = read_scan(menpo3d_file("template.ply"), units=units)
    lms = read_landmarks(menpo3d_file("template.ljson"), scale=scan.scale)
    return scan, lms


# ---------------------------------------------------------------------------------------------- fsaverage

#: The ``mne`` release whose wheel the fsaverage head is read from (its ``mne/data/fsaverage`` files).
MNE_VERSION = "1.13.2"


class FsaverageHead(NamedTuple):
    """MNE's fsaverage scalp: vertices ``(V, 3)`` in mm (MRI surface RAS: x right, y anterior, z superior),
    triangles ``(T, 3)``, and fiducials ``{"lpa", "nasion", "rpa"}`` in mm (empty when the wheel has none)."""

    vertices: np.ndarray
    triangles: np.ndarray
    fiducials: dict


def mne_wheel(version: str = MNE_VERSION) -> Path:
    """The ``mne-<version>`` wheel, downloaded from PyPI into the cache once (never installed).

    Raises:
        FacemorphError: pip failed (no network, no such version); the message carries pip's last lines.
    """
    return _pip_download(f"mne=={version}", f"mne-{version}-*.whl", ["--only-binary=:all:"], f"the mne=={version} wheel")


def mne_file(name: str, version: str = MNE_VERSION) -> Path | None:
    """``mne/data/fsaverage/<name>`` extracted from the wheel into the cache (once); None if the wheel lacks it."""
    import zipfile

    out_dir = cache_dir() / f"mne-{version}-fsaverage"
    out = out_dir / name
    if out.exists():
        return out
    whl = mne_wheel(version)
    member = f"mne/data/fsaverage/{name}"
    out_dir.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(whl) as zf:
        try:
            src = zf.open(member)
        except KeyError:
            return None
        fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f".{name}.")
        with src, os.fdopen(fd, "wb") as fh:
            shutil.copyfileobj(src, fh)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out)
    return out


def fsaverage_head(version: str = MNE_VERSION) -> FsaverageHead:
    """MNE's fsaverage head surface ``fsaverage-head.fif`` (2,033 vertices) and the fiducials of
    ``fsaverage-fiducials.fif`` beside it, in mm, read with ``mne`` (``pip install 'facemorph[model]'``).

    Raises:
        MissingDependencyError: ``mne`` is not installed. FacemorphError: the download or the file failed.
    """
    from .errors import require

    mne = require("mne", "model", "reading MNE's fsaverage head (FIF files)")
    head = mne_file("fsaverage-head.fif", version)
    if head is None:
        raise FacemorphError(f"the mne=={version} wheel has no mne/data/fsaverage/fsaverage-head.fif")
    surfs = mne.read_bem_surfaces(str(head), verbose=False)
    if not surfs:
        raise FacemorphError(f"{head}: no surface")
    s = surfs[0]
    verts = np.asarray(s["rr"], dtype=np.float64) * 1000.0  # metres -> mm
    tris = np.asarray(s["tris"], dtype=np.int64)
    fid: dict[str, np.ndarray] = {}
    fpath = mne_file("fsaverage-fiducials.fif", version)
    if fpath is not None:
        pts, frame = mne.io.read_fiducials(str(fpath), verbose=False)
        if int(frame) != int(s["coord_frame"]):
            log.warning("fsaverage fiducials are in coordinate frame %s, the head in %s; fiducials left out", frame, s["coord_frame"])
        else:
            names = {1: "lpa", 2: "nasion", 3: "rpa"}  # FIFFV_POINT_LPA / NASION / RPA
            for p in pts:
                k = names.get(int(p["ident"]))
                if k is not None:
                    fid[k] = np.asarray(p["r"], dtype=np.float64) * 1000.0
    return FsaverageHead(verts, tris, fid)


__all__ += ["MNE_VERSION", "FsaverageHead", "mne_wheel", "mne_file", "fsaverage_head"]
