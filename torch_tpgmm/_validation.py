"""Input checks shared by every model: each raises ``ValueError`` naming the argument."""
from __future__ import annotations

from typing import Iterable

import torch
from torch import Tensor


def check_positive_int(value, name: str, allow_zero: bool = False) -> int:
    """``value`` as an int > 0 (>= 0 with ``allow_zero``)."""
    if isinstance(value, bool) or not isinstance(value, (int,)) and not (
        torch.is_tensor(value) and value.numel() == 1 and not value.is_floating_point()
    ):
        try:
            import numpy as np

            if isinstance(value, np.integer):
                value = int(value)
            else:
                raise TypeError
        except TypeError:
            raise ValueError(f"{name}: expected an int, got {value!r}") from None
    value = int(value)
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name}: must be {'>= 0' if allow_zero else '> 0'}, got {value}")
    return value


def check_tensor(x, name: str, dtype: torch.dtype | None = None) -> Tensor:
    """A finite floating-point tensor (numpy arrays are converted)."""
    if not torch.is_tensor(x):
        try:
            import numpy as np

            if isinstance(x, np.ndarray):
                x = torch.from_numpy(x)
            else:
                raise TypeError
        except TypeError:
            raise ValueError(f"{name}: expected a tensor, got {type(x).__name__}") from None
    if not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: dtype {x.dtype} does not match the model's {dtype}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains NaN or Inf")
    return x


def check_data(
    X, n_features: int, batch_shape: torch.Size = torch.Size(), name: str = "X", dtype: torch.dtype | None = None
) -> Tensor:
    """Data of shape ``(*batch_shape, N, D)``, finite, floating, of the model's dtype."""
    X = check_tensor(X, name, dtype)
    expect = len(batch_shape) + 2
    if X.dim() != expect or X.shape[-1] != n_features or X.shape[:-2] != batch_shape:
        raise ValueError(
            f"{name}: expected shape ({', '.join(map(str, batch_shape)) + ', ' if batch_shape else ''}N, {n_features}), "
            f"got {tuple(X.shape)}"
        )
    if X.shape[-2] == 0:
        raise ValueError(f"{name}: no datapoints")
    return X


def progress_bar(iterable: Iterable, enabled: bool, desc: str):
    """Wrap ``iterable`` in a tqdm bar when ``enabled`` (off by default everywhere)."""
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, leave=False)
