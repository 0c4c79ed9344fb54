"""PbDlib's task-parameterized demonstrations (``Data02.mat`` and the ``taskParams*.mat`` frame sets).

S. Calinon's PbDlib for MATLAB ships 2-D demonstrations with two candidate frames; they are
GPL-3.0 and not part of this package (a clone of the repository has copies in ``tests/data``,
origin and licence in its README): :func:`load_pbdlib` reads them from the folder it is given.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["load_pbdlib"]


def _frames_from_struct(p, dtype):
    ps = p if hasattr(p, "__len__") else [p]
    A = torch.tensor(np.stack([np.atleast_2d(q.A) for q in ps]), dtype=dtype)
    b = torch.tensor(np.stack([np.atleast_1d(q.b) for q in ps]), dtype=dtype)
    return A, b


def load_pbdlib(name: str, folder, dtype=torch.float64) -> dict:
    """Load PbDlib's ``<name>.mat`` (e.g. ``"Data02"``) and every ``taskParams*.mat`` beside it.

    Parameters
    ----------
    name : str
        The demonstrations' file stem.
    folder : str or os.PathLike
        A folder holding ``pbdlib-matlab/<name>.mat`` (such as a clone's ``tests/data``) or the
        ``.mat`` files themselves.
    dtype : torch.dtype, default torch.float64
        Of the tensors returned.

    Returns
    -------
    dict
        ``"demos"``: list of Tensor (T_m, D), rows (time, x1, x2); ``"A"``: Tensor (M, P, D, D)
        and ``"b"``: Tensor (M, P, D), the frames of each demonstration; ``"new"``:
        ``{file_stem: (A (S, P, D, D), b (S, P, D))}``, the new situations.

    Raises
    ------
    FileNotFoundError
        If ``<name>.mat`` is not in ``folder`` (or its ``pbdlib-matlab``), or ``folder`` is None.
    """
    import scipy.io as sio

    if folder is None:
        raise FileNotFoundError(f"folder: needed, a folder with pbdlib-matlab/{name}.mat (a clone's tests/data)")
    folder = Path(folder)
    base = folder / "pbdlib-matlab" if (folder / "pbdlib-matlab").is_dir() else folder
    path = base / f"{name}.mat"
    if not path.is_file():
        raise FileNotFoundError(f"folder: {path} not found (expected pbdlib-matlab/{name}.mat in {folder}, "
                                "as in a clone's tests/data)")
    d = sio.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    demos, As, bs = [], [], []
    for m in d["s"]:
        demos.append(torch.tensor(m.Data0.T, dtype=dtype).contiguous())
        A, b = _frames_from_struct(m.p, dtype)
        As.append(A)
        bs.append(b)
    new = {}
    for f in sorted(base.glob("taskParams*.mat")):
        t = sio.loadmat(str(f), squeeze_me=True, struct_as_record=False)["taskParams"]
        t = t if hasattr(t, "__len__") else [t]
        pairs = [_frames_from_struct(e.p, dtype) for e in t]
        new[f.stem] = (torch.stack([a for a, _ in pairs]), torch.stack([b for _, b in pairs]))
    return {"demos": demos, "A": torch.stack(As), "b": torch.stack(bs), "new": new}
