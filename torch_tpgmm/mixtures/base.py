"""The base class of every mixture fitted by EM: one fit template (scikit-learn's ``BaseMixture``).

:class:`BaseMixture` is an :class:`~torch_tpgmm.core.estimator.Estimator` (hyperparameters in the
constructor, ``get_params`` / ``set_params``) that also validates the EM hyperparameters
(:data:`~torch_tpgmm.mixtures.em.EM_PARAMS`, :func:`~torch_tpgmm.mixtures.em.check_em_params`:
``init``, ``max_iter``, ``tol``, ``reg_covar``, ``n_init``, ``n_iter_no_change``, ``keep``,
``random_state``, ``progress``) and owns the fit:

1. the model's ``fit(X, ..., *, lengths=None)`` validates the data (nothing changes yet) and
   calls :meth:`BaseMixture._fit_em` with the checked data;
2. :meth:`_em_prepare` builds what EM needs from the data (pure: the model is not touched);
3. the one EM driver (:func:`~torch_tpgmm.mixtures.em.fit_em`) runs from :meth:`_em_initial`
   (the initialiser's responsibilities through the model's M-step) or, with ``init="none"``,
   from :meth:`_em_current` (warm start), alternating :meth:`_em_e_step` and :meth:`_em_m_step`
   under the driver's rules (history, stopping, ``keep``, ``n_init``, batches, progress bar,
   :class:`~torch_tpgmm.exceptions.ConvergenceWarning`);
4. only then the model moves to the data's dtype and device, stores the returned parameters
   (:meth:`_em_store`) and records the fit: ``n_iter_``, ``converged_``,
   ``log_likelihood_history_``, ``best_log_likelihood_``, ``lower_bound_``, ``reg_covar_`` and
   ``data_range_`` (per feature, the training data's min and max, ``(*b, 2, D)``: the input range
   of ``regress``, :func:`~torch_tpgmm.mixtures.gmr.check_extrapolation`).

So a refused or failed fit leaves the model as it was. A model supplies the steps; it never
rewrites the preamble.
"""
from __future__ import annotations

from functools import partial

import torch
from torch import Tensor

from ..core.estimator import Estimator
from ..core.validation import as_generator
from .em import EM_PARAMS, check_em_params, fit_em, record_fit
from .initialisation import WARM_START

__all__ = ["BaseMixture", "data_range", "scores"]


def scores(values: Tensor):
    """The return convention of ``score`` / ``bic`` / ``aic``.

    Never part of a graph: to differentiate the likelihood use ``log_prob`` (or the module's forward).

    Parameters
    ----------
    values : Tensor () or (*b,)
        Per-model values.

    Returns
    -------
    float or Tensor (*b,)
        A Python float for a 0-dim value, else the detached tensor.
    """
    values = values.detach()
    return float(values) if values.dim() == 0 else values


def data_range(X: Tensor) -> Tensor:
    """Per feature, the min and max of the data (the input range of ``regress``).

    Parameters
    ----------
    X : Tensor (*b, N, D)
        Data.

    Returns
    -------
    Tensor (*b, 2, D)
        Detached; row 0 the minima, row 1 the maxima.
    """
    X = X.detach()
    return torch.stack([X.amin(-2), X.amax(-2)], -2)


class BaseMixture(Estimator):
    """The EM fit template of every mixture (module docstring). Subclasses give the steps:

    - ``_em_prepare(data) -> state`` (pure), ``_em_initial(state, generator) -> params``,
      ``_em_current(state) -> params`` (warm start), ``_em_e_step(state, params) -> (ll, stats)``,
      ``_em_m_step(state, stats) -> params``, ``_em_store(state, params)``, optionally
      ``_em_diagnose(state, params)`` (raise a precise ``ValueError`` before the driver's
      "non-finite log-likelihood");
    - ``_em_desc`` (the progress bar's label), ``_warm_start`` (whether ``init="none"`` is offered),
      ``_em_batch_shape`` (leading dims of independent models fitted at once).
    """

    _em_desc = "EM"
    _warm_start = True
    _fitted_attrs = ("n_iter_", "converged_", "log_likelihood_history_", "best_log_likelihood_", "lower_bound_",
                     "reg_covar_", "data_range_")

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        params = super()._check_params(params)
        params.update(check_em_params({k: params[k] for k in EM_PARAMS if k in params}, warm_start=cls._warm_start))
        return params

    @property
    def _em_batch_shape(self) -> torch.Size:
        return torch.Size(getattr(self, "batch_shape", ()))

    # ------------------------------------------------------------------ the template
    def _fit_em(self, data, X: Tensor, input_range: Tensor | None = None, steps=None):
        """Run the fit (module docstring) on checked ``data`` (whatever the model's steps take);
        ``X (*b, N, D)`` is the data in global coordinates: its dtype and device become the
        model's, its per-feature range ``data_range_`` (or ``input_range`` when given).
        ``steps``: an object with the ``_em_*`` steps to use instead of the model's own (the
        sufficient-statistics steps of :mod:`torch_tpgmm.mixtures.chunked`: distributed and
        streaming fits); ``X`` is then any chunk (its dtype and device) and ``input_range`` given."""
        steps = self if steps is None else steps
        if self.init == WARM_START:
            self._check_fitted("fit (init='none' starts EM from the current parameters)")
        with torch.no_grad():
            state = steps._em_prepare(data)
        generator = as_generator(self.random_state)

        def initial():
            return steps._em_current(state) if self.init == WARM_START else steps._em_initial(state, generator)

        result = fit_em(initial, partial(steps._em_e_step, state), partial(steps._em_m_step, state),
                        n_init=self.n_init, batch_shape=self._em_batch_shape, progress=self.progress,
                        desc=self._em_desc, max_iter=self.max_iter, tol=self.tol,
                        n_iter_no_change=self.n_iter_no_change, keep=self.keep,
                        diagnose=partial(steps._em_diagnose, state))
        # the fit succeeded: now the model follows the data's dtype and device and takes the result
        if X.dtype != self.dtype or X.device != self.device:
            self.to(dtype=X.dtype, device=X.device)
        with torch.no_grad():
            steps._em_store(state, result.params)
        record_fit(self, result, self.max_iter, self.tol, self.n_iter_no_change)
        self.reg_covar_ = self.reg_covar
        self.data_range_ = data_range(X) if input_range is None else input_range
        self._mark_fitted()
        return self

    def _single(self, what: str) -> None:
        """Refuse ``what`` on a batch of models (the methods that take one model): a ``ValueError``
        naming ``batch_shape``."""
        if self._em_batch_shape:
            raise ValueError(f"batch_shape: {what} takes one model (batch_shape=()), this {type(self).__name__} has "
                             f"batch_shape={tuple(self._em_batch_shape)}")

    def _em_prepare(self, data):
        return data

    def _em_current(self, state):  # pragma: no cover - models with _warm_start define it
        raise NotImplementedError(f"{type(self).__name__}: no warm start")

    def _em_diagnose(self, state, params) -> None:
        return None
