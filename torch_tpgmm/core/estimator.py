"""Estimators: hyperparameters in the constructor, ``get_params`` / ``set_params`` (scikit-learn's API).

Every model of the library that learns from data (the mixtures, the baselines, the DMP)
derives from :class:`Estimator` (with ``nn.Module``):

- **the constructor** takes every hyperparameter and validates it there
  (:meth:`Estimator._check_params`, one method per class that extends its parent's), naming the
  bad argument in a ``ValueError``; ``fit`` takes data only;
- :meth:`~Estimator.get_params` returns the constructor's arguments (read from the attributes of
  the same names; ``dtype`` and ``device`` are those of the current parameters), so
  ``type(m)(**m.get_params())`` is an unfitted model with the same hyperparameters (scikit-learn's
  ``clone``);
- :meth:`~Estimator.set_params` validates the new values *before* changing anything (a refused call
  leaves the model as it was). Changing a **structural** argument (one that fixes the shapes of the
  parameters, listed in ``_structural_params``: ``n_components``, ``n_features``, ...) rebuilds the
  parameters and **un-fits** the model (its fitted attributes go); any other change (``max_iter``,
  ``reg_covar``, ``init``, ...) keeps the fitted parameters and only affects the next ``fit``;
  ``dtype`` / ``device`` move the model (``.to``);
- persistence (:class:`~torch_tpgmm.core.persistence.PersistentModel`): ``save`` keeps every
  hyperparameter (a ``torch.Generator`` ``random_state`` is saved as ``None``); ``load_state_dict``
  checks that the structural ones match, and keeps the receiving model's other hyperparameters.

A subclass's constructor validates and stores its arguments with ``self._configure(locals())``
and builds its tensors in ``_build(dtype, device)`` (called again by ``set_params`` when a
structural argument changes).
"""
from __future__ import annotations

import inspect

import torch

from .persistence import PersistentModel, _plain
from .validation import check_model_dtype

__all__ = ["Estimator"]

#: constructor arguments that are not hyperparameters but where the parameters live
_PLACEMENT = ("dtype", "device")


class Estimator(PersistentModel):
    """Mixin (before ``nn.Module`` in the bases) of every estimator: see the module docstring."""

    #: constructor arguments that fix the shapes of the parameters (changing one un-fits the model)
    _structural_params: tuple[str, ...] = ()
    #: constructor arguments stored under another attribute name (e.g. DMP's ``forcing``, whose
    #: attribute would hide the method ``forcing``); the checked dict of ``_check_params`` uses the attribute names
    _param_attributes: dict = {}
    _param_names_cache: dict = {}

    # ------------------------------------------------------------------ construction
    @classmethod
    def _param_names(cls) -> tuple[str, ...]:
        """The constructor's argument names, in order (``dtype`` and ``device`` included)."""
        names = Estimator._param_names_cache.get(cls)
        if names is None:
            sig = inspect.signature(cls.__init__)
            names = tuple(n for n, p in sig.parameters.items() if n != "self"
                          and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD))
            Estimator._param_names_cache[cls] = names
        return names

    @classmethod
    def _check_params(cls, params: dict) -> dict:
        """Validate the hyperparameters (every constructor argument but ``dtype``/``device``):
        a new dict of checked values; ``ValueError`` naming the first bad one. Pure: reads nothing
        of the model but its class. Subclasses extend it (``params = super()._check_params(params)``)."""
        return dict(params)

    def _configure(self, values: dict) -> None:
        """The constructor's body: ``values`` its ``locals()``; checks the hyperparameters, stores
        them as attributes of the same names, builds the tensors."""
        names = self._param_names()
        missing = [n for n in names if n not in values]
        if missing:  # pragma: no cover - a subclass constructor that does not pass its locals()
            raise TypeError(f"{type(self).__name__}._configure: missing {missing}")
        params = self._check_params({n: values[n] for n in names if n not in _PLACEMENT})
        dtype = check_model_dtype(values.get("dtype"))
        for k, v in params.items():
            setattr(self, self._param_attributes.get(k, k), v)
        self._build(dtype, values.get("device"))

    def _build(self, dtype: torch.dtype, device) -> None:
        """Register the parameters, buffers and sub-modules that the structural hyperparameters
        define (unfitted values). Called by the constructor and after a structural ``set_params``."""

    # ------------------------------------------------------------------ the estimator API
    def get_params(self, deep: bool = True) -> dict:
        """The constructor's arguments as a dict.

        ``type(m)(**m.get_params())`` builds an unfitted model with the same hyperparameters
        (scikit-learn's ``clone``).

        Parameters
        ----------
        deep : bool, default True
            Accepted for scikit-learn's signature (no hyperparameter is itself an estimator).

        Returns
        -------
        dict
            The hyperparameters as stored; ``dtype`` and ``device`` of the current parameters.
        """
        out = {k: getattr(self, self._param_attributes.get(k, k)) for k in self._param_names() if k not in _PLACEMENT}
        names = self._param_names()
        if "dtype" in names:
            out["dtype"] = self.dtype
        if "device" in names:
            out["device"] = self.device
        return out

    def set_params(self, **params) -> "Estimator":
        """Set hyperparameters (scikit-learn's semantics); returns ``self``.

        Every value is validated as in the constructor before anything changes (a refused call
        leaves the model bit-identical). A change of a structural argument (``_structural_params``)
        rebuilds the parameters and un-fits the model; ``dtype`` / ``device`` move it; any other
        change keeps the fitted parameters and takes effect at the next ``fit``.

        Parameters
        ----------
        **params
            Constructor arguments by name.

        Returns
        -------
        self

        Raises
        ------
        ValueError
            Naming the argument: an unknown name or an invalid value.
        """
        if not params:
            return self
        names = self._param_names()
        for k in params:
            if k not in names:
                raise ValueError(f"{k}: not a parameter of {type(self).__name__} (its parameters: {', '.join(names)})")
        attr = self._param_attributes
        current = {k: getattr(self, attr.get(k, k)) for k in names if k not in _PLACEMENT}
        checked = self._check_params({**current, **{k: v for k, v in params.items() if k not in _PLACEMENT}})
        dtype = check_model_dtype(params["dtype"]) if params.get("dtype") is not None else None
        device = torch.device(params["device"]) if params.get("device") is not None else None
        structural = [k for k in self._structural_params
                      if k in params and not _same(checked[attr.get(k, k)], current[k])]
        for k, v in checked.items():
            setattr(self, k, v)
        if structural:
            dt, dev = dtype or self.dtype, device or self.device
            for registry in (self._parameters, self._buffers, self._modules):
                registry.clear()
            self._unfit()
            self._build(dt, dev)
        elif dtype is not None or device is not None:
            self.to(dtype=dtype or self.dtype, device=device or self.device)
        return self

    def _unfit(self) -> None:
        """Forget the fit: the fitted flag and every fitted attribute (public names ending in ``_``)."""
        self._mark_fitted(False)
        for k in [k for k in vars(self) if k.endswith("_") and not k.startswith("_")]:
            delattr(self, k)

    @property
    def device(self) -> torch.device:
        """Where the parameters live (CPU for a model without tensors)."""
        for t in self.parameters():
            return t.device
        for t in self.buffers():
            return t.device
        return torch.device("cpu")

    # ------------------------------------------------------------------ persistence
    def _config(self) -> dict:
        """Every hyperparameter as plain data (a ``torch.Generator`` random_state is saved as None)."""
        out = {}
        for k in self._param_names():
            if k in _PLACEMENT:
                continue
            v = getattr(self, self._param_attributes.get(k, k))
            out[k] = None if isinstance(v, torch.Generator) else _plain(v)
        return out

    def _load_checked_keys(self) -> tuple[str, ...]:
        """The hyperparameters a loaded state must agree on: the structural ones."""
        return self._structural_params


def _same(a, b) -> bool:
    """Equality of two checked hyperparameter values (plain data)."""
    try:
        return bool(_plain(a) == _plain(b))
    except (TypeError, RuntimeError):  # pragma: no cover - values without equality
        return a is b

