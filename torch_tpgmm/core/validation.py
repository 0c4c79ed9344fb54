"""Input checks for every public entry point (the one validation module of the library).

Each check raises ``ValueError`` (or ``TypeError`` for an argument of the wrong kind
altogether) whose message starts with the argument's name, e.g. ``"X: contains NaN or
Inf"``. Checks run at the public door of a method, never inside a hot loop.

Policy, the same everywhere:

- **dtype**: data and parameters are float32 or float64. float16, bfloat16, complex, integer
  and bool tensors are rejected (torch's CPU Cholesky has no half kernels, and EM in half
  precision loses most of the digits it needs).
- **numpy arrays** are accepted wherever a tensor is and converted with
  ``torch.from_numpy`` (no copy); Python lists are not (their dtype would be guessed).
- **finiteness**: NaN and Inf are rejected, and so are finite values so large that their
  squares overflow (``|x| > sqrt(finfo.max) / 1e3``, about 1.3e151 in float64 and 1.8e16 in
  float32), because squared distances of such values are Inf and then NaN.
- **scalars**: ints by type (``bool`` is not an int; numpy integers and integer 0-d tensors
  are) and range; floats by range and finiteness.
"""
from __future__ import annotations

import contextlib
import contextvars
import math
from typing import Iterable, Sequence

import torch
from torch import Tensor

__all__ = ["FLOAT_DTYPES", "ArgumentTypeError", "as_tensor", "check_dtype", "check_int", "check_positive_int",
           "check_positive_ints", "check_float", "check_positive_float", "check_tensor", "check_arguments", "validating", "trusted", "check_data", "check_lengths", "check_sequences", "check_x_in",
           "check_sample_weight", "check_model_dtype", "check_parameters", "check_parameter_shapes", "check_batch_shape",
           "check_choice", "check_bool",
           "check_random_state", "as_generator", "torch_generator", "numpy_rng", "int_seed",
           "outside_stacklevel", "progress_bar"]

FLOAT_DTYPES = (torch.float32, torch.float64)


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong kind (a float where an int is needed, a list where a tensor
    is). A ``TypeError``, and a ``ValueError`` too: every bad input to the library is a
    ``ValueError`` naming the argument."""


# ---------------------------------------------------------------------- scalars
def check_int(value, name: str, minimum: int | None = 1, maximum: int | None = None) -> int:
    """``value`` as a Python int in ``[minimum, maximum]``.

    Accepts ``int``, NumPy integers and integer one-element tensors; rejects ``bool`` and
    floats (even integral ones: ``2.0`` components is a bug upstream).

    Parameters
    ----------
    value : int, numpy integer or integer Tensor
        The value.
    name : str
        Argument name used in error messages.
    minimum : int or None, default 1
        Lower bound (inclusive), None for none.
    maximum : int or None, default None
        Upper bound (inclusive), None for none.

    Returns
    -------
    int

    Raises
    ------
    ArgumentTypeError
        If ``value`` is not an integer.
    ValueError
        If it is out of bounds.
    """
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok and torch.is_tensor(value):
        ok = value.numel() == 1 and not value.is_floating_point() and not value.is_complex() \
            and value.dtype != torch.bool
    if not ok:
        try:
            import numpy as np

            ok = isinstance(value, np.integer)
        except ImportError:  # pragma: no cover - numpy is a dependency
            pass
    if not ok:
        raise ArgumentTypeError(f"{name}: expected an int, got {value!r} ({type(value).__name__})")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name}: expected an int <= {maximum}, got {value}")
    return value


def check_positive_int(value, name: str, allow_zero: bool = False) -> int:
    """``value`` as an int > 0 (>= 0 with ``allow_zero``).

    Parameters
    ----------
    value : int, numpy integer or integer Tensor
        The value.
    name : str
        Argument name used in error messages.
    allow_zero : bool, default False
        Accept 0.

    Returns
    -------
    int

    Raises
    ------
    ArgumentTypeError
        If ``value`` is not an integer.
    ValueError
        If it is negative (or zero without ``allow_zero``).
    """
    return check_int(value, name, minimum=0 if allow_zero else 1)


def check_positive_ints(params: dict, names: Sequence[str]) -> dict:
    """The entries ``names`` of ``params`` (model sizes such as ``n_components``, ``n_frames``,
    ``n_features``) as ints > 0, each checked by :func:`check_positive_int`.

    Parameters
    ----------
    params : dict
        Constructor parameters by name; must hold every entry of ``names``.
    names : sequence of str
        The entries to check, in the order their errors are raised.

    Returns
    -------
    dict
        ``{name: int}`` for every entry of ``names`` (``params`` is not modified), to
        ``params.update`` with.

    Raises
    ------
    ArgumentTypeError
        If an entry is not an integer.
    ValueError
        If an entry is < 1, naming it.
    """
    return {k: check_positive_int(params[k], k) for k in names}


def check_float(value, name: str, minimum: float | None = None, maximum: float | None = None,
                strict_minimum: bool = False, allow_inf: bool = False) -> float:
    """``value`` as a finite Python float in ``[minimum, maximum]``.

    Parameters
    ----------
    value : float, int, numpy scalar or one-element real Tensor
        The value.
    name : str
        Argument name used in error messages.
    minimum : float or None, default None
        Lower bound (inclusive unless ``strict_minimum``).
    maximum : float or None, default None
        Upper bound (inclusive).
    strict_minimum : bool, default False
        Require ``value > minimum``.
    allow_inf : bool, default False
        Accept infinite values.

    Returns
    -------
    float

    Raises
    ------
    ArgumentTypeError
        If ``value`` is not a real number (bools and complex numbers included).
    ValueError
        If it is NaN, infinite (unless allowed) or out of bounds.
    """
    if isinstance(value, bool) or isinstance(value, complex) or (
            torch.is_tensor(value) and (value.numel() != 1 or value.is_complex())):
        raise ArgumentTypeError(f"{name}: expected a real number, got {value!r}")
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{name}: expected a real number, got {value!r} ({type(value).__name__})") from None
    if math.isnan(f) or (math.isinf(f) and not allow_inf):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if minimum is not None and (f < minimum or (strict_minimum and f == minimum)):
        raise ValueError(f"{name}: expected a number {'>' if strict_minimum else '>='} {minimum:g}, got {f:g}")
    if maximum is not None and f > maximum:
        raise ValueError(f"{name}: expected a number <= {maximum:g}, got {f:g}")
    return f


def check_positive_float(value, name: str, minimum: float = 0.0) -> float:
    """``value`` as a finite float > 0 (and >= ``minimum`` when given > 0).

    Parameters
    ----------
    value : float, int, numpy scalar or one-element real Tensor
        The value.
    name : str
        Argument name used in error messages.
    minimum : float, default 0.0
        Lower bound (inclusive) on top of positivity.

    Returns
    -------
    float

    Raises
    ------
    ArgumentTypeError
        If ``value`` is not a real number.
    ValueError
        If it is not finite, not positive, or below ``minimum``.
    """
    f = check_float(value, name, 0.0, strict_minimum=True)
    if f < minimum:
        raise ValueError(f"{name}: expected a number >= {minimum:g}, got {f:g}")
    return f


# ---------------------------------------------------------------------- tensors
def as_tensor(x, name: str) -> Tensor:
    """A tensor, or a NumPy array converted without a copy.

    Parameters
    ----------
    x : Tensor or numpy.ndarray
        The value.
    name : str
        Argument name used in error messages.

    Returns
    -------
    Tensor
        ``x`` itself, or a tensor sharing the array's memory.

    Raises
    ------
    ArgumentTypeError
        If ``x`` is anything else (a Python list, a scalar, ...).
    """
    if torch.is_tensor(x):
        return x
    try:
        import numpy as np

        if isinstance(x, np.ndarray):
            return torch.from_numpy(x)
    except (ImportError, TypeError):  # numpy object arrays etc.
        pass
    raise ArgumentTypeError(f"{name}: expected a tensor (or numpy array), got {type(x).__name__}")


def check_dtype(x: Tensor, name: str, dtype: torch.dtype | None = None) -> Tensor:
    """``x`` must be float32 or float64 (and ``dtype`` when given).

    Parameters
    ----------
    x : Tensor
        The value.
    name : str
        Argument name used in error messages.
    dtype : torch.dtype or None, default None
        The dtype required, when given.

    Returns
    -------
    Tensor
        ``x`` unchanged.

    Raises
    ------
    ValueError
        If ``x`` is complex, reduced precision, integer or bool, or not of ``dtype``.
    """
    if x.dtype not in FLOAT_DTYPES:
        kind = "a complex" if x.is_complex() else "a reduced-precision" if x.is_floating_point() else "an integer/bool"
        raise ValueError(f"{name}: dtype {x.dtype} is {kind} dtype; expected float32 or float64")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: dtype {x.dtype} does not match the model's {dtype}")
    return x


def max_abs(dtype: torch.dtype) -> float:
    """The largest magnitude accepted in data of ``dtype``: squares (and sums of a few
    thousand of them) stay finite."""
    return math.sqrt(torch.finfo(dtype).max) / 1e3


def check_finite(x: Tensor, name: str) -> Tensor:
    """No NaN/Inf, and no value so large that its square overflows (see the module doc)."""
    if x.numel() == 0:
        return x
    big = float(x.detach().abs().max())       # one reduction: max propagates NaN, |Inf| is Inf
    if not math.isfinite(big):
        raise ValueError(f"{name}: contains NaN or Inf")
    if big > max_abs(x.dtype):
        raise ValueError(f"{name}: values up to {big:.3g} would overflow in squared distances "
                         f"(max {max_abs(x.dtype):.3g} in {x.dtype}); rescale the data")
    return x


def check_arguments(optional: tuple = (), **spec) -> tuple:
    """Check the tensor arguments of a public function and return them.

    ``spec`` maps each argument's name to ``(value, dims)``: ``dims`` names its trailing
    dimensions, one letter each (``"KDD"``: a ``(..., K, D, D)`` tensor); a letter binds a size
    across the arguments, a trailing ``"!"`` marks a Cholesky factor (positive diagonal), a trailing
    ``"?"`` skips the finiteness check (the caller checks after masking); a value of
    ``None`` is skipped for the names in ``optional`` and refused for the others. Checked in order: a tensor (a NumPy
    array is converted), floating point, one dtype for all, the trailing sizes, the leading
    (batch) dimensions broadcastable, finite. Every error names the argument.

    Parameters
    ----------
    optional : tuple of str, default ()
        Names whose value may be ``None``.
    **spec : tuple (value, str)
        Each argument's value and trailing dimensions, as above.

    Returns
    -------
    tuple
        The values as tensors, in the order of ``spec``.

    Raises
    ------
    TypeError (ArgumentTypeError)
        If a value is not a tensor or array, or not floating point.
    ValueError
        If dtypes differ, a size does not match, batch shapes do not broadcast, or a value holds
        NaN/Inf (or a factor a non-positive diagonal).
    """
    out, sizes, batches, first = [], {}, [], None
    for name, (value, dims) in spec.items():
        if value is None and name in optional:
            out.append(None)
            continue
        factor, finite = dims.endswith("!"), not dims.endswith("?")
        dims = dims.rstrip("!?")
        if not torch.is_tensor(value):
            try:
                import numpy as np
                value = torch.from_numpy(value) if isinstance(value, np.ndarray) else value
            except (ImportError, TypeError) as err:
                raise ArgumentTypeError(f"{name}: expected a tensor (or numpy array), got {type(value).__name__}") from err
            if not torch.is_tensor(value):
                raise ArgumentTypeError(f"{name}: expected a tensor (or numpy array), got {type(value).__name__}")
        if value.dtype not in FLOAT_DTYPES:
            raise ArgumentTypeError(f"{name}: expected a floating-point tensor ({', '.join(map(str, FLOAT_DTYPES))}), "
                                    f"got {value.dtype}")
        if first is None:
            first = (name, value.dtype)
        elif value.dtype != first[1]:
            raise ValueError(f"{name}: dtype {value.dtype} differs from {first[0]}'s {first[1]}; convert one of them")
        if value.dim() < len(dims):
            raise ValueError(f"{name}: expected shape (..., {', '.join(dims)}), got {tuple(value.shape)}")
        trailing = value.shape[value.dim() - len(dims):]
        for letter, size in zip(dims, trailing):
            if letter in sizes and sizes[letter][0] != size:
                raise ValueError(f"{name}: expected shape (..., {', '.join(dims)}) with {letter} = {sizes[letter][0]} "
                                 f"(from {sizes[letter][1]}), got {tuple(value.shape)}")
            sizes.setdefault(letter, (size, name))
        batches.append((name, value.shape[:value.dim() - len(dims)]))
        if finite:
            check_finite(value, name)
        if factor and value.numel() and not bool((value.diagonal(dim1=-2, dim2=-1) > 0).all()):
            raise ValueError(f"{name}: a Cholesky factor needs a positive diagonal (a singular or invalid covariance)")
        out.append(value)
    try:
        torch.broadcast_shapes(*(b for _, b in batches))
    except RuntimeError as err:
        names = " and ".join(f"{n} {tuple(b)}" for n, b in batches)
        raise ValueError(f"{names.split(' ')[0]}: leading (batch) dimensions do not broadcast: {names}") from err
    return tuple(out)



# ---------------------------------------------------------------------- when to check
# The public functions of core.gaussian and the manifolds check their arguments (finite, and
# positive diagonals of Cholesky factors), as ``torch.distributions`` does with
# ``validate_args``, except with autograd off (``torch.no_grad()`` / ``torch.inference_mode()``):
# the library's EM loops and no-grad GMR run there on parameters valid by construction, and a
# check costs a device sync per call (~5 us, a few per cent of a small EM iteration); and inside
# :func:`trusted` (gradient refinement, whose optimiser may try a non-finite point and is built
# to reject it). A user's call with autograd on (the default) is always checked.
_TRUSTED: contextvars.ContextVar[bool] = contextvars.ContextVar("torch_tpgmm_gaussian_trusted", default=False)


def validating() -> bool:
    """Whether the public functions check their arguments here: autograd on and not inside
    :func:`trusted`.

    Returns
    -------
    bool
    """
    return torch.is_grad_enabled() and not _TRUSTED.get()


@contextlib.contextmanager
def trusted():
    """Skip the argument checks of :mod:`torch_tpgmm.core.gaussian` and the manifolds inside the
    block (library internals only).

    Returns
    -------
    contextlib.AbstractContextManager
    """
    token = _TRUSTED.set(True)
    try:
        yield
    finally:
        _TRUSTED.reset(token)


def check_tensor(x, name: str, dtype: torch.dtype | None = None, device: torch.device | str | None = None,
                 finite: bool = True) -> Tensor:
    """A float32/float64 tensor (NumPy arrays converted), of ``dtype`` and on ``device`` when given.

    Parameters
    ----------
    x : Tensor or numpy.ndarray
        The value.
    name : str
        Argument name used in error messages.
    dtype : torch.dtype or None, default None
        Required dtype, when given.
    device : torch.device, str or None, default None
        Required device, when given.
    finite : bool, default True
        Also require finite values, not so large that their squares overflow
        (:func:`check_finite`).

    Returns
    -------
    Tensor

    Raises
    ------
    ArgumentTypeError
        If ``x`` is not a tensor or array.
    ValueError
        If the dtype, device or finiteness is wrong.
    """
    x = check_dtype(as_tensor(x, name), name, dtype)
    if device is not None and x.device != torch.device(device):
        raise ValueError(f"{name}: on device {x.device}, the model is on {device}")
    return check_finite(x, name) if finite else x


def check_data(
    X, n_features: int, batch_shape: torch.Size = torch.Size(), name: str = "X", dtype: torch.dtype | None = None,
    device: torch.device | str | None = None, min_points: int = 1,
) -> Tensor:
    """Data of shape ``(*batch_shape, N, D)``: finite, float32/float64, of the model's dtype.

    Parameters
    ----------
    X : Tensor or numpy.ndarray (*batch_shape, N, n_features)
        The data, rows as datapoints.
    n_features : int
        Expected ``D``.
    batch_shape : torch.Size, default ()
        Expected leading batch shape (independent models).
    name : str, default "X"
        Argument name used in error messages.
    dtype : torch.dtype or None, default None
        The model's dtype, when the data must match it.
    device : torch.device, str or None, default None
        The model's device, when the data must be on it.
    min_points : int, default 1
        Smallest acceptable ``N``.

    Returns
    -------
    Tensor (*batch_shape, N, n_features)
        ``X`` as a tensor.

    Raises
    ------
    ValueError
        If the shape, dtype, device or finiteness is wrong, or ``N < min_points``.
    ArgumentTypeError
        If ``X`` is not a tensor or array.
    """
    X = check_tensor(X, name, dtype, device)
    batch_shape = torch.Size(batch_shape)
    expect = len(batch_shape) + 2
    if X.dim() != expect or X.shape[-1] != n_features or X.shape[:-2] != batch_shape:
        raise ValueError(
            f"{name}: expected shape ({', '.join(map(str, batch_shape)) + ', ' if batch_shape else ''}N, {n_features}), "
            f"got {tuple(X.shape)}"
        )
    if X.shape[-2] < max(min_points, 1):
        raise ValueError(f"{name}: {X.shape[-2]} datapoints, need at least {max(min_points, 1)}")
    return X


def check_x_in(x_in, n_in: int, name: str = "x_in", dtype: torch.dtype | None = None,
               device: torch.device | str | None = None, min_dim: int = 2) -> Tensor:
    """A regression query ``(..., T, Di)`` whose last dimension is ``n_in = len(input_dims)``.

    Parameters
    ----------
    x_in : Tensor or numpy.ndarray (..., T, Di)
        The query inputs.
    n_in : int
        Expected ``Di``.
    name : str, default "x_in"
        Argument name used in error messages.
    dtype : torch.dtype or None, default None
        The model's dtype, when the query must match it.
    device : torch.device, str or None, default None
        The model's device, when the query must be on it.
    min_dim : int, default 2
        Fewest dimensions accepted.

    Returns
    -------
    Tensor (..., T, Di)

    Raises
    ------
    ValueError
        If the shape, dtype, device or finiteness is wrong.
    """
    x_in = check_tensor(x_in, name, dtype, device)
    if x_in.dim() < min_dim:
        raise ValueError(f"{name}: expected {'(T, Di)' if min_dim >= 2 else '(..., Di)'} with Di = {n_in}, "
                         f"got shape {tuple(x_in.shape)}")
    if x_in.shape[-1] != n_in:
        raise ValueError(f"{name}: last dimension {x_in.shape[-1]} != len(input_dims)={n_in}")
    return x_in


def check_lengths(lengths: Sequence[int] | Tensor | None, N: int, min_length: int = 1,
                  name: str = "lengths") -> list[int]:
    """Demonstration lengths: ints >= ``min_length`` that sum to ``N``.

    Parameters
    ----------
    lengths : sequence of int, integer Tensor, or None
        Samples per demonstration; None means one demonstration of ``N`` samples.
    N : int
        Number of datapoints the lengths must add up to.
    min_length : int, default 1
        Shortest acceptable demonstration.
    name : str, default "lengths"
        Argument name used in error messages.

    Returns
    -------
    list of int

    Raises
    ------
    ValueError
        If an entry is not a positive int, the sum is not ``N``, or a demonstration is shorter
        than ``min_length``.
    """
    if lengths is None:
        lengths = [N]
    if torch.is_tensor(lengths):
        if lengths.is_floating_point() or lengths.is_complex():
            raise ValueError(f"{name}: expected ints, got a tensor of dtype {lengths.dtype}")
        lengths = lengths.reshape(-1).tolist()
    if isinstance(lengths, (str, bytes)) or not isinstance(lengths, Iterable):
        raise ValueError(f"{name}: expected a sequence of ints, got {lengths!r}")
    try:
        out = [int(v) for v in lengths]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a sequence of ints, got {lengths!r}") from exc
    if any(isinstance(v, bool) for v in lengths) or any(int(v) != v for v in lengths):
        raise ValueError(f"{name}: every demonstration length must be an int, got {list(lengths)!r}")
    if not out or any(v <= 0 for v in out):
        raise ValueError(f"{name}: every demonstration length must be a positive int, got {out}")
    if sum(out) != N:
        raise ValueError(f"{name}: sum {sum(out)} != number of datapoints N={N}")
    if min(out) < min_length:
        raise ValueError(f"{name}: every demonstration needs at least {min_length} samples, got {min(out)}")
    return out


def check_sequences(X, n_features: int, *, lengths: Sequence[int] | Tensor | None = None, name: str = "X"
                    ) -> tuple[Tensor, list[int]]:
    """Sequences as rows with ``lengths``, or a batch of equal-length sequences.

    Parameters
    ----------
    X : Tensor or numpy.ndarray (N, D) or (M, T, D)
        Rows of all sequences, or a batch of ``M`` sequences of ``T`` steps.
    n_features : int
        Expected ``D``.
    lengths : sequence of int or None, default None
        Samples per sequence for rows (:func:`check_lengths`; None: one sequence); must be None
        for a batch.
    name : str, default "X"
        Argument name used in error messages.

    Returns
    -------
    X : Tensor (N, D) or (M, T, D)
    lengths : list of int

    Raises
    ------
    ValueError
        If the shape is wrong, ``lengths`` is given with a batch, or ``lengths`` is invalid.
    """
    X = check_tensor(X, name)
    if X.dim() == 3:
        if lengths is not None:
            raise ValueError("lengths: must be None when X is a batch (M, T, D) of sequences")
        if X.shape[-1] != n_features:
            raise ValueError(f"{name}: expected last dimension {n_features}, got {tuple(X.shape)}")
        M, T = X.shape[:2]
        if T < 1 or M < 1:
            raise ValueError(f"{name}: empty batch of sequences {tuple(X.shape)}")
        return X, [T] * M
    if X.dim() != 2 or X.shape[-1] != n_features:
        raise ValueError(f"{name}: expected shape (N, {n_features}) or (M, T, {n_features}), got {tuple(X.shape)}")
    return X, check_lengths(lengths, X.shape[0])


def check_sample_weight(sample_weight, shape: Sequence[int], like: Tensor, name: str = "sample_weight") -> Tensor | None:
    """Per-datapoint weights: finite, >= 0, not all zero for any model.

    Parameters
    ----------
    sample_weight : Tensor, numpy.ndarray or None
        The weights, of shape ``shape``; None for equal weights.
    shape : sequence of int
        Expected shape, ``(N,)`` or ``(*b, N)`` for batched models.
    like : Tensor
        Tensor whose dtype and device the weights take.
    name : str, default "sample_weight"
        Argument name used in error messages.

    Returns
    -------
    Tensor or None
        The weights cast to ``like``'s dtype and device, or None.

    Raises
    ------
    ValueError
        If the shape is wrong, a weight is negative or not finite, or all weights of a model are 0.
    """
    if sample_weight is None:
        return None
    w = check_tensor(sample_weight, name)
    if w.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(w.shape)}")
    if bool((w < 0).any()):
        raise ValueError(f"{name}: weights must be >= 0")
    if w.numel() and not bool((w > 0).any(-1).all()):
        raise ValueError(f"{name}: all weights are zero (for at least one model)")
    return w.to(device=like.device, dtype=like.dtype)


def check_model_dtype(dtype) -> torch.dtype:
    """A model's ``dtype`` argument: None (torch's default dtype) or float32/float64.

    Parameters
    ----------
    dtype : torch.dtype or None
        The requested dtype.

    Returns
    -------
    torch.dtype
        ``torch.float32`` or ``torch.float64``.

    Raises
    ------
    ValueError
        If the dtype is not float32 or float64.
    """
    dtype = torch.get_default_dtype() if dtype is None else dtype
    if dtype not in FLOAT_DTYPES:
        raise ValueError(f"dtype: {dtype} is not supported; expected torch.float32 or torch.float64")
    return dtype


def check_parameters(weights, means, covariances) -> tuple[Tensor, Tensor, Tensor]:
    """Inputs of ``from_parameters``: finite float32/float64 tensors (NumPy arrays converted).

    Weights and covariances are cast to the means' dtype and device; shapes are the caller's to
    check.

    Parameters
    ----------
    weights : Tensor or numpy.ndarray (..., K)
        Mixture weights.
    means : Tensor or numpy.ndarray (..., K, D)
        Component means.
    covariances : Tensor or numpy.ndarray (..., K, D, D)
        Component covariances.

    Returns
    -------
    weights, means, covariances : Tensor
        The three tensors, of the means' dtype and device.

    Raises
    ------
    ValueError
        If a tensor is of an unsupported dtype or holds NaN/Inf.
    """
    means = check_tensor(means, "means")
    weights = check_tensor(weights, "weights").to(dtype=means.dtype, device=means.device)
    covariances = check_tensor(covariances, "covariances").to(dtype=means.dtype, device=means.device)
    return weights, means, covariances


def check_parameter_shapes(weights: Tensor, covariances: Tensor, weights_shape: Sequence[int],
                           covariances_shape: Sequence[int]) -> None:
    """Shapes of the weights and covariances given to ``from_parameters``, and positive weights.

    The values themselves (dtype, NaN/Inf) are :func:`check_parameters`'s; positive
    definiteness of the covariances is checked by their Cholesky factorisation.

    Parameters
    ----------
    weights : Tensor (*weights_shape)
        Mixture weights, typically (*b, K).
    covariances : Tensor (*covariances_shape)
        Component covariances, typically (*b, K, D, D) or (*b, P, K, Dj, Dj).
    weights_shape : sequence of int
        The expected shape of ``weights``.
    covariances_shape : sequence of int
        The expected shape of ``covariances``.

    Raises
    ------
    ValueError
        Naming ``weights`` or ``covariances`` on a wrong shape, ``weights`` if one is <= 0.
    """
    weights_shape, covariances_shape = tuple(weights_shape), tuple(covariances_shape)
    if weights.shape != weights_shape:
        raise ValueError(f"weights: expected shape {weights_shape}, got {tuple(weights.shape)}")
    if covariances.shape != covariances_shape:
        raise ValueError(f"covariances: expected shape {covariances_shape}, got {tuple(covariances.shape)}")
    if bool((weights <= 0).any()):
        raise ValueError("weights: must be positive")


def check_batch_shape(value, name: str = "batch_shape") -> torch.Size:
    """Leading dims of independent models: a sequence of ints >= 1.

    Parameters
    ----------
    value : sequence of int
        The dims.
    name : str, default "batch_shape"
        The argument's name, for the message.

    Returns
    -------
    torch.Size

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) for anything but a sequence of ints >= 1.
    """
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise ArgumentTypeError(f"{name}: expected a sequence of ints, got {value!r}")
    return torch.Size(check_int(v, name) for v in value)


def check_choice(value, name: str, choices: Sequence[str]) -> str:
    """``value`` must be one of ``choices``.

    Parameters
    ----------
    value : str
        The value given.
    name : str
        The argument's name, for the message.
    choices : sequence of str
        The valid values.

    Returns
    -------
    str
        ``value``.

    Raises
    ------
    ValueError
        Naming the argument and the choices.
    """
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name}: expected one of {tuple(choices)}, got {value!r}")
    return value


def check_bool(value, name: str) -> bool:
    """``value`` as a bool (``bool`` or numpy bool; not 0/1 ints, which are usually a mistake).

    Parameters
    ----------
    value : bool
        The value given.
    name : str
        The argument's name, for the message.

    Returns
    -------
    bool

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) for anything but a bool.
    """
    try:
        import numpy as np

        if isinstance(value, np.bool_):
            return bool(value)
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    if not isinstance(value, bool):
        raise ArgumentTypeError(f"{name}: expected True or False, got {value!r} ({type(value).__name__})")
    return value


def check_random_state(value, name: str = "random_state"):
    """The one randomness convention of the library's estimators (scikit-learn's ``random_state``):

    - ``None``: torch's global random number generator;
    - an int ``>= 0``: a fresh ``torch.Generator`` seeded with it at every use, so every call
      (e.g. every ``fit``) draws the same numbers;
    - a ``torch.Generator``: used as it is, its state advances with every draw.

    Parameters
    ----------
    value : None, int or torch.Generator
        The value given.
    name : str, default "random_state"
        The argument's name, for the message.

    Returns
    -------
    None, int or torch.Generator
        The value (an int as a Python int).

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) naming the argument, for anything else.
    """
    if value is None or isinstance(value, torch.Generator):
        return value
    try:
        return check_int(value, name, minimum=0)
    except ValueError:
        raise ArgumentTypeError(f"{name}: expected None, an int >= 0 or a torch.Generator, got {value!r}") from None


def as_generator(random_state) -> torch.Generator | None:
    """The ``torch.Generator`` of a checked ``random_state`` (:func:`check_random_state`).

    Parameters
    ----------
    random_state : None, int or torch.Generator
        A checked value.

    Returns
    -------
    torch.Generator or None
        None for the global generator, a freshly seeded one for an int, the generator itself.
    """
    if random_state is None or isinstance(random_state, torch.Generator):
        return random_state
    return torch.Generator().manual_seed(int(random_state))


def torch_generator(random_state, name: str = "random_state") -> torch.Generator | None:
    """The ``torch.Generator`` of an unchecked ``random_state``: :func:`check_random_state` then
    :func:`as_generator`, the one door of every helper that draws with torch.

    Parameters
    ----------
    random_state : None, int or torch.Generator
        The value given (:func:`check_random_state`).
    name : str, default "random_state"
        The argument's name, for the message.

    Returns
    -------
    torch.Generator or None
        None for torch's global generator, a freshly seeded one for an int, the generator itself.

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) naming the argument, for anything else.
    """
    return as_generator(check_random_state(random_state, name))


def numpy_rng(random_state, name: str = "random_state"):
    """A ``numpy.random.Generator`` with the meaning of :func:`check_random_state`, for the helpers
    that draw with NumPy (teachers, simulator noise):

    - ``None``: seeded from torch's global generator (so ``torch.manual_seed`` fixes it too);
    - an int ``>= 0``: ``numpy.random.default_rng(int)``, the same numbers at every use;
    - a ``torch.Generator``: seeded by one draw from it (it advances);
    - a ``numpy.random.Generator``: used as it is (it advances), so one stream can be threaded
      through several helpers.

    Parameters
    ----------
    random_state : None, int, torch.Generator or numpy.random.Generator
        The value given.
    name : str, default "random_state"
        The argument's name, for the message.

    Returns
    -------
    numpy.random.Generator

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) naming the argument, for anything else.
    """
    import numpy as np

    if isinstance(random_state, np.random.Generator):
        return random_state
    try:
        value = check_random_state(random_state, name)
    except ArgumentTypeError:
        raise ArgumentTypeError(f"{name}: expected None, an int >= 0, a torch.Generator or a numpy.random.Generator, "
                                f"got {random_state!r}") from None
    if isinstance(value, int):
        return np.random.default_rng(value)
    seed = torch.randint(0, 2**63 - 1, (), generator=value, dtype=torch.int64)
    return np.random.default_rng(int(seed))


def int_seed(random_state, name: str = "random_state") -> int:
    """One integer seed from a ``random_state``, for the experiments and tasks that derive several
    independent NumPy streams from one seed (``numpy.random.default_rng([seed, k])``) or hand it to
    worker processes and record it:

    - an int ``>= 0``: the int itself (so an int gives the streams it always gave);
    - ``None``: one draw from torch's global generator (``torch.manual_seed`` fixes it);
    - a ``torch.Generator``: one draw from it (it advances);
    - a ``numpy.random.Generator``: one draw from it (it advances).

    Parameters
    ----------
    random_state : None, int, torch.Generator or numpy.random.Generator
        The value given.
    name : str, default "random_state"
        The argument's name, for the message.

    Returns
    -------
    int
        A seed in ``[0, 2**63 - 1)``.

    Raises
    ------
    ArgumentTypeError
        (a ``ValueError``) naming the argument, for anything else.
    """
    import numpy as np

    if isinstance(random_state, np.random.Generator):
        return int(random_state.integers(0, 2**63 - 1))
    try:
        value = check_random_state(random_state, name)
    except ArgumentTypeError:
        raise ArgumentTypeError(f"{name}: expected None, an int >= 0, a torch.Generator or a numpy.random.Generator, "
                                f"got {random_state!r}") from None
    if isinstance(value, int):
        return value
    return int(torch.randint(0, 2**63 - 1, (), generator=value, dtype=torch.int64))


def _in_package(frame) -> bool:
    """Whether a stack frame runs code of this package (a file below ``torch_tpgmm/``)."""
    import os

    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep  # torch_tpgmm/
    return os.path.abspath(frame.f_code.co_filename).startswith(pkg)


def outside_stacklevel() -> int:
    """The ``stacklevel`` of the first frame outside the package (counted from the caller of this
    function): a warning then points at the user's call, whatever wraps it inside the library.

    Returns
    -------
    int
    """
    import sys

    frame, level = sys._getframe(1), 1
    while frame is not None and _in_package(frame):
        frame, level = frame.f_back, level + 1
    return level


def progress_bar(iterable: Iterable, enabled: bool, desc: str):
    """Wrap ``iterable`` in a tqdm bar when ``enabled`` (off by default everywhere).

    Parameters
    ----------
    iterable : Iterable
        What is iterated over.
    enabled : bool
        Show the bar.
    desc : str
        The bar's label.

    Returns
    -------
    Iterable
        ``iterable`` itself, or a tqdm wrapper of it.
    """
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, leave=False)
