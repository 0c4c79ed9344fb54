"""Data sets stored as ``.npy`` shards on disk, read one shard at a time (streaming EM).

:class:`NpyShards` is a map-style ``torch.utils.data.Dataset`` whose item ``i`` is shard ``i``
as a tensor ``(n_i, D)`` (memory-mapped, copied once into a tensor): iterate it directly or
through ``DataLoader(shards, batch_size=None)`` (worker processes read ahead), and pass it to
:func:`~torch_tpgmm.mixtures.streaming.fit_chunks`, which reads every shard once per EM pass.
:func:`write_shards` cuts an array (or a generator of blocks) into such shards.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch

__all__ = ["NpyShards", "write_shards"]


class NpyShards(torch.utils.data.Dataset):
    """Shards ``paths`` (``.npy`` files of 2-D float arrays ``(n_i, D)``, the same D and dtype).

    Parameters
    ----------
    paths : sequence of str or Path, or a directory (its ``*.npy`` files in sorted order)
    dtype : torch.dtype, optional
        Convert each shard to this dtype (default: the file's).

    Raises
    ------
    ValueError
        ``paths``: empty, a missing file, or a file that is not a 2-D float array.
    """

    def __init__(self, paths: Sequence[str | Path] | str | Path, dtype: torch.dtype | None = None):
        if isinstance(paths, (str, Path)) and Path(paths).is_dir():
            paths = sorted(Path(paths).glob("*.npy"))
        paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
        if not paths:
            raise ValueError("paths: no .npy shard given")
        for p in paths:
            if not p.is_file():
                raise ValueError(f"paths: {p} is not a file")
            a = np.load(p, mmap_mode="r")
            if a.ndim != 2 or a.dtype.kind != "f":
                raise ValueError(f"paths: {p} holds a {a.dtype} array of shape {a.shape}, expected 2-D floats")
        self.paths = paths
        self.dtype = dtype

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self):
        """The shards in order, one tensor at a time (a new iterator each time: re-iterable)."""
        return (self[i] for i in range(len(self)))

    def __getitem__(self, i: int) -> torch.Tensor:
        """Shard ``i`` as a tensor (n_i, D)."""
        t = torch.from_numpy(np.array(np.load(self.paths[i], mmap_mode="r")))
        return t if self.dtype is None else t.to(self.dtype)


def write_shards(blocks: np.ndarray | torch.Tensor | Iterable, directory: str | Path, rows_per_shard: int | None = None,
                 prefix: str = "shard") -> list[Path]:
    """Write ``.npy`` shards into ``directory``: an array ``(N, D)`` cut every ``rows_per_shard``
    rows, or an iterable of blocks (one shard each). Returns the paths in order.
    ``ValueError`` naming ``rows_per_shard`` if an array is given without a positive one."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if isinstance(blocks, (np.ndarray, torch.Tensor)):
        if not (isinstance(rows_per_shard, int) and rows_per_shard > 0):
            raise ValueError(f"rows_per_shard: expected a positive int with an array, got {rows_per_shard!r}")
        arr = blocks
        blocks = (arr[s:s + rows_per_shard] for s in range(0, arr.shape[0], rows_per_shard))
    paths = []
    for i, b in enumerate(blocks):
        p = directory / f"{prefix}-{i:05d}.npy"
        np.save(p, b.numpy() if torch.is_tensor(b) else np.asarray(b))
        paths.append(p)
    return paths
