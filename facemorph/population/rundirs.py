"""A batch's run directories: which subjects are done, their customized models, and their correspondence."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .stats import PopulationError


def read_run_models(run_dir) -> tuple:
    """A run directory's customized host (``host.exf``) and muscles (``muscles/*.exf``, by file stem).

    Raises:
        FileNotFoundError: no ``host.exf``. FileFormatError: a malformed file.
    """
    from ..io.exformat import read_ex

    d = Path(run_dir)
    host_path = d / "host.exf"
    if not host_path.exists():
        raise FileNotFoundError(2, "no customized host in the run directory", str(host_path))
    host = read_ex(host_path)
    muscles = {p.stem: read_ex(p) for p in sorted((d / "muscles").glob("*.exf"))}
    return host, muscles


def _same_layout(a, b) -> str | None:
    """Why meshes ``a`` and ``b`` are not in correspondence (None when they are)."""
    if a.basis != b.basis:
        return f"basis {b.basis_name()} vs {a.basis_name()}"
    if a.n_elements != b.n_elements or not np.array_equal(a.element_ids, b.element_ids):
        return f"{b.n_elements} elements vs {a.n_elements} (or other element identifiers)"
    if a.n_nodes != b.n_nodes or not np.array_equal(a.node_ids, b.node_ids):
        return f"{b.n_nodes} nodes vs {a.n_nodes} (or other node identifiers)"
    if a.n_params != b.n_params or not (np.array_equal(a.param_node, b.param_node)
                                        and np.array_equal(a.param_label, b.param_label)
                                        and np.array_equal(a.param_version, b.param_version)):
        return f"another DOF layout ({b.n_params} nodal parameters vs {a.n_params}, or other labels/versions)"
    if not a.same_topology(b):
        return "another element DOF map (node sharing, scale factors or value labels)"
    return None


def check_correspondence(models: Mapping[str, tuple]) -> None:
    """Check that every subject's ``(host, {muscle: mesh})`` matches the first one's: the same element and node
    identifiers, DOF layout and element DOF map, and the same muscles with the same layouts.

    Raises:
        PopulationError: naming the subject (and the structure) that differs and how.
    """
    items = list(models.items())
    if not items:
        raise PopulationError("no subjects")
    ref_id, (ref_host, ref_muscles) = items[0]
    for sid, (host, muscles) in items[1:]:
        why = _same_layout(ref_host, host)
        if why:
            raise PopulationError(f"subject {sid}: its host is not in correspondence with subject {ref_id}'s: {why}",
                                  sid)
        if set(muscles) != set(ref_muscles):
            extra, missing = sorted(set(muscles) - set(ref_muscles)), sorted(set(ref_muscles) - set(muscles))
            raise PopulationError(f"subject {sid}: other muscles than subject {ref_id}"
                                  + (f"; extra {', '.join(extra)}" if extra else "")
                                  + (f"; missing {', '.join(missing)}" if missing else ""), sid)
        for name in ref_muscles:
            why = _same_layout(ref_muscles[name], muscles[name])
            if why:
                raise PopulationError(f"subject {sid}: muscle {name} is not in correspondence with subject "
                                      f"{ref_id}'s: {why}", sid)


def done_run_dirs(batch_dir) -> tuple[dict[str, Path], dict[str, dict]]:
    """The subjects of a batch output folder: ``(done, failed)``, ``done`` mapping id → run directory for each
    ``<batch_dir>/subjects/<id>/`` with a ``DONE`` file, ``failed`` id → ``{"reason": ...}`` for the others
    (``facemorph batch``'s ``ERROR.json`` record when there is one, else the run's ``FAILED`` text, else
    "incomplete run").

    Raises:
        FileNotFoundError: no ``subjects`` folder.
    """
    root = Path(batch_dir) / "subjects"
    if not root.is_dir():
        raise FileNotFoundError(2, "not a batch output folder (no subjects/ folder)", str(root))
    done, failed = {}, {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if (d / "DONE").exists():
            done[d.name] = d
        elif (d / "ERROR.json").exists():  # facemorph batch's record of a failed subject
            try:
                err = json.loads((d / "ERROR.json").read_text(encoding="utf-8"))
            except ValueError:
                err = {}
            err = dict(err) if isinstance(err, dict) else {}
            err.setdefault("reason", f"{err.get('type', 'error')}: {err.get('message', 'see ERROR.json')}")
            failed[d.name] = err
        elif (d / "FAILED").exists():
            failed[d.name] = {"reason": (d / "FAILED").read_text(encoding="utf-8", errors="replace").strip()}
        else:
            failed[d.name] = {"reason": "incomplete run (no DONE file)"}
    return done, failed

