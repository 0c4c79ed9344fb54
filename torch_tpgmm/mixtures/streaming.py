"""EM for data larger than memory: exact EM by passes over chunks, and stepwise online EM.

:func:`fit_chunks` runs the ordinary EM of a model (GMM, WrappedGMM, TPGMM; the HMM of
:mod:`torch_tpgmm.baselines`) with its E-step's sufficient statistics summed chunk by chunk
(:mod:`torch_tpgmm.mixtures.statistics`): each EM iteration is one pass over the chunks, and the
fitted model equals the in-memory fit on the concatenated chunks up to the order of the
floating-point sums (the same initialisation, stopping rule, ``keep`` rule and ``n_init``). The
chunks are read again at every pass, so a re-iterable is needed (a list, a
``torch.utils.data.DataLoader``, :class:`~torch_tpgmm.datasets.shards.NpyShards`), and the memory
is that of one chunk and its responsibilities. Before EM it reads the chunks once (twice for a
float64 GMM with full covariances and D <= 8) for the number of datapoints, the centring shift,
the data range and the quadratic E-step's rounding bound; the initialising M-step is one more
pass. With ``distributed=True`` each rank streams its own chunks and the statistics are also
all-reduced (:mod:`torch_tpgmm.mixtures.distributed`).

:func:`fit_online` is stepwise online EM (Cappé & Moulines 2009, "On-line
expectation-maximization algorithm for latent data models", J. R. Stat. Soc. B 71(3)): one E-step
per chunk, the running normalised statistics updated by a Robbins-Monro step,

    s_{t+1} = (1 - gamma_{t+1}) s_t + gamma_{t+1} sbar(chunk_{t+1}; theta_t),
    gamma_t = (t + t0)^(-alpha),  0.5 < alpha <= 1,                                  (O.1)

and the parameters ``theta_{t+1}`` the M-step (3.5)-(3.6) of ``s_{t+1}``. It is not the maximum
likelihood fit: its result depends on the chunk order, the step sizes and the number of chunks,
and converges to a stationary point of the likelihood only as the number of chunks grows (for
finite data, with ``alpha <= 1`` the early chunks are forgotten geometrically slowly); it costs one
E-step per chunk instead of one pass per iteration.
"""
from __future__ import annotations

from typing import Iterable

import torch

from ..core import gaussian as G
from ..core.validation import check_float, check_positive_int
from .distributed import reducer as make_reducer
from .statistics import GMMStatistics, statistics_steps

__all__ = ["fit_chunks", "fit_online"]


def fit_chunks(model, chunks: Iterable, *, distributed: bool = False, cache: bool = False):
    """Fit ``model`` by exact EM from ``chunks`` (module docstring); returns ``model``.

    Parameters
    ----------
    model : GMM, WrappedGMM, TPGMM or baselines.HMM
        Its hyperparameters (``init``, ``max_iter``, ``tol``, ``n_init``, ...) apply as in ``fit``;
        ``init="kmeans"`` needs ``cache=True`` (it runs on all the data).
    chunks : re-iterable
        Each chunk ``X (n, D)`` (tensor or NumPy array) or ``(X, lengths)``; TP-GMM ``(X, frames)``
        or ``(X, frames, lengths)``; HMM ``(X, lengths)``. All chunks of one dtype; ``lengths``
        with every chunk or with none (then the data, in chunk order, are one demonstration).
    distributed : bool
        Also all-reduce the statistics over the default ``torch.distributed`` process group
        (each rank passes its own chunks; rank order is data order).
    cache : bool
        Keep the prepared chunks in memory between passes (faster; memory of all the chunks).

    Returns
    -------
    model
        Fitted, with the records of ``fit`` (``n_iter_``, ``converged_``,
        ``log_likelihood_history_``, ``best_log_likelihood_``, ``data_range_``, ...).

    Raises
    ------
    ValueError
        Naming the argument: a bad chunk (``X``, ``frames``, ``lengths``), ``chunks`` empty or a
        one-shot iterator, ``distributed`` not a bool or without a process group, ``init``
        ``"kmeans"`` without ``cache``, a batch of models (``model``).
    """
    red = make_reducer(distributed)
    if isinstance(chunks, (torch.Tensor,)) or not hasattr(chunks, "__iter__"):
        raise ValueError(f"chunks: expected an iterable of chunks, got {type(chunks).__name__}")
    if iter(chunks) is chunks:
        raise ValueError("chunks: a one-shot iterator cannot be read once per EM pass; pass a re-iterable "
                         "(a list, a DataLoader, NpyShards)")
    steps = statistics_steps(model, chunks, red, cache)
    with torch.no_grad():
        steps._summarise()
    like = torch.empty(0, dtype=steps.dtype, device=steps.device)
    return model._fit_em(None, like, input_range=steps.range, steps=steps)


def fit_online(model, chunks: Iterable, *, n_epochs: int = 1, alpha: float = 0.6, t0: float = 2.0,
               warmup: int = 1):
    """Stepwise online EM (O.1) for a :class:`~torch_tpgmm.GMM` (module docstring); returns ``model``.

    Parameters
    ----------
    model : GMM
        ``covariance_type``, ``reg_covar`` and ``init`` (``"kbins"``, ``"kmeans"`` or
        ``"random"``, applied to the first ``warmup`` chunks) as in ``fit``.
    chunks : iterable
        Chunks ``X (n_t, D)`` (tensors or NumPy arrays; a ``(X, lengths)`` tuple's lengths are
        ignored). A one-shot iterator is fine with ``n_epochs=1``.
    n_epochs : int
        Passes over ``chunks``.
    alpha, t0 : float
        Step sizes ``gamma_t = (t + t0)^(-alpha)``, ``0.5 < alpha <= 1``, ``t0 >= 1``.
    warmup : int
        Chunks whose in-memory EM fit (the model's own ``fit``) gives ``theta_0`` and whose
        normalised statistics are ``s_0``.

    Returns
    -------
    model
        With the parameters of the last M-step; ``n_chunks_seen_``, ``online_log_likelihood_``
        ((T,) tensor: each chunk's mean log-likelihood under the parameters before its update),
        ``data_range_`` of the chunks seen.

    Raises
    ------
    ValueError
        Naming the argument (``alpha``, ``t0``, ``n_epochs``, ``warmup``, ``X`` of a chunk, ``model``).
    """
    from .gmm import GMM
    if not isinstance(model, GMM) or type(model)._em_e_step is not GMM._em_e_step or tuple(model.batch_shape):
        raise ValueError("model: stepwise online EM takes one GMM (batch_shape=())")
    alpha = check_float(alpha, "alpha")
    if not 0.5 < alpha <= 1:
        raise ValueError(f"alpha: expected 0.5 < alpha <= 1 (Cappé & Moulines 2009), got {alpha}")
    t0 = check_float(t0, "t0", minimum=1.0)
    n_epochs = check_positive_int(n_epochs, "n_epochs")
    warmup = check_positive_int(warmup, "warmup")
    steps = GMMStatistics(model, [], None, cache=False)
    it = (c for _ in range(n_epochs) for c in chunks)
    first = []
    for ch in it:
        first.append(steps._check_chunk(ch))
        if len(first) == warmup:
            break
    if not first:
        raise ValueError("chunks: no data")
    X0 = torch.cat([c.X for c in first])
    model.fit(X0)  # theta_0: the in-memory EM of the warm-up chunks
    steps.shift = X0.mean(0)  # the statistics are moments of data centred by the warm-up mean
    steps.dtype, steps.device = X0.dtype, X0.device
    steps.one_pass = model.covariance_type == "full"
    steps.quadratic = False
    full = steps.one_pass
    D = model.n_features
    lo, hi = X0.amin(0), X0.amax(0)
    eps = torch.finfo(X0.dtype).eps

    def normalised(c, params):
        R, ll = steps._e_step_chunk(c, params)
        nk, S1 = R.sum(-1), R @ c.Xc
        S2 = R @ c.moments if full else R @ c.Xc.pow(2)
        return ll / c.n, (nk / c.n, S1 / c.n, S2 / c.n)

    def params_of(s):
        w, S1, S2 = s
        # (3.5)-(3.6) from the running moments, one-pass (no second pass over past chunks exists)
        nk = w + 10 * eps
        mu = S1 / nk.unsqueeze(-1)
        if full:
            cov = S2.unflatten(-1, (D, D)) / nk[..., None, None] - mu.unsqueeze(-1) * mu.unsqueeze(-2)
            L = G.cholesky(cov + model.reg_covar * torch.eye(D, dtype=cov.dtype, device=cov.device),
                           "covariances (increase reg_covar)")
        else:
            var = (S2 / nk.unsqueeze(-1) - mu.pow(2)).clamp_min(0) + model.reg_covar
            L = torch.diag_embed(var.sqrt())
        return nk.log(), mu, L

    with torch.no_grad():
        params = (model.log_weights.detach(), model.means.detach() - steps.shift, model.scale_tril.detach())
        c0 = steps._prepare_chunk(SimpleChunk(X0))
        _, s = normalised(c0, params)
        history, t = [], 0
        for raw in it:
            ch = steps._check_chunk(raw)
            lo, hi = torch.minimum(lo, ch.X.amin(0)), torch.maximum(hi, ch.X.amax(0))
            c = steps._prepare_chunk(ch)
            ll, sbar = normalised(c, params)
            history.append(float(ll))
            t += 1
            gamma = (t + t0) ** (-alpha)
            s = tuple((1 - gamma) * a + gamma * b for a, b in zip(s, sbar))
            params = params_of(s)
        lw, mu, L = params
        model.set_parameters(lw, mu + steps.shift, L)
    model.n_chunks_seen_ = t + len(first)
    model.online_log_likelihood_ = torch.tensor(history, dtype=X0.dtype)
    model.data_range_ = torch.stack([lo, hi])
    return model


class SimpleChunk:
    """A checked chunk of :class:`~torch_tpgmm.mixtures.statistics.GMMStatistics` from X (n, D)."""

    def __init__(self, X):
        self.X, self.n, self.lengths, self.dtype, self.device = X, X.shape[0], None, X.dtype, X.device
