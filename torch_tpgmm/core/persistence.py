"""Fitted state, hyperparameters with the weights, ``save`` / ``load``: one mixin for every model.

A model class lists the constructor arguments that define it in ``_config_keys`` (read
back from attributes of the same names, plain Python values) and inherits:

- ``_check_fitted(method)``: raises :class:`~torch_tpgmm.exceptions.NotFittedError` on a
  model built by its constructor and never fitted (``fit``, ``from_parameters``,
  ``load_state_dict`` of a fitted model's state and ``load`` mark it fitted);
- ``get_extra_state`` / ``set_extra_state``: the hyperparameters, the fitted flag and the
  plain attributes that ``fit`` sets (``_fitted_attrs``) travel in the ``state_dict`` (key
  ``_extra_state``); loading into a model built with other
  hyperparameters is a ``ValueError`` naming the hyperparameter;
- ``load_state_dict``: a missing key, a wrong shape or a NaN / +inf value is a
  ``ValueError`` naming the key (not torch's ``RuntimeError``); buffers whose shape is set
  by ``fit`` (``_free_shape_keys``) take the shape of the state;
- ``save(path)`` and the class method ``load(path)``: the configuration and the
  ``state_dict`` in one file, read back with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import os
from typing import Any

import torch
from torch import Tensor, nn

from ..exceptions import NotFittedError

__all__ = ["PersistentModel"]

_FORMAT = "torch_tpgmm/1"


def _plain(v: Any) -> Any:
    """Hyperparameters as plain, ``weights_only``-loadable values."""
    if isinstance(v, (torch.Size, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if torch.is_tensor(v):
        return v.tolist()
    return v


_REGISTRY: dict[str, type] = {}


class PersistentModel:
    """Mixin (before ``nn.Module`` in the bases) of every model: see the module docstring."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        _REGISTRY[cls.__name__] = cls

    #: constructor arguments that define the model, read from attributes of the same name
    _config_keys: tuple[str, ...] = ()
    #: state_dict keys whose shape is set by ``fit`` (resized on load instead of rejected)
    _free_shape_keys: tuple[str, ...] = ()
    #: plain (non-tensor) attributes set by ``fit`` that travel in the extra state
    _fitted_attrs: tuple[str, ...] = ()
    _fitted: bool = False

    # ------------------------------------------------------------------ fitted state
    def _config(self) -> dict:
        return {k: _plain(getattr(self, k)) for k in self._config_keys}

    def _mark_fitted(self, fitted: bool = True):
        self._fitted = bool(fitted)
        return self

    @property
    def is_fitted(self) -> bool:
        """True after ``fit``, ``from_parameters``, ``load`` or loading a fitted model's state."""
        return self._fitted

    def _check_fitted(self, method: str) -> None:
        if not self._fitted:
            raise NotFittedError(
                f"{type(self).__name__}.{method}: the model is not fitted; call fit (or build it with "
                "from_parameters, load_state_dict of a fitted model, or load) first"
            )

    # ------------------------------------------------------------------ state_dict
    def get_extra_state(self) -> dict:
        """The model's extra state stored in its ``state_dict`` (key ``_extra_state``).

        Returns
        -------
        dict
            The class name, the hyperparameters (``config``), whether the model is fitted and its
            fitted attributes (EM histories and the like).
        """
        state = {"class": type(self).__name__, "config": self._config(), "fitted": bool(self._fitted)}
        if self._fitted_attrs:
            # tensors (e.g. the EM histories) stay tensors, so a loaded model has the same types
            state["fitted_attrs"] = {k: (v.detach().clone() if torch.is_tensor(v) else _plain(v))
                                     for k, v in ((k, getattr(self, k, None)) for k in self._fitted_attrs)}
        return state

    def set_extra_state(self, state) -> None:
        """Restore the extra state written by :meth:`get_extra_state`.

        Parameters
        ----------
        state : dict
            The ``_extra_state`` entry of a ``state_dict``.

        Raises
        ------
        ValueError
            If ``state`` is not a torch_tpgmm model's extra state, or a hyperparameter in it
            differs from this model's (build the model with the same arguments, or use :meth:`load`).
        """
        if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
            raise ValueError("state_dict: '_extra_state' is not a torch_tpgmm model's extra state")
        mine = self._config()
        for k, v in state["config"].items():
            if k in mine and mine[k] != v:
                raise ValueError(
                    f"state_dict: hyperparameter {k!r} is {v!r} in the state but {mine[k]!r} in this "
                    f"{type(self).__name__}; build the model with the same arguments, or use {type(self).__name__}.load(path)"
                )
        for k, v in (state.get("fitted_attrs") or {}).items():
            if k in self._fitted_attrs:
                setattr(self, k, v)
        self._fitted = bool(state.get("fitted", False))

    def _before_load(self, state_dict) -> None:
        """Make room for what ``fit`` creates: sub-models of a ``ModuleList`` (rebuilt from
        their saved class and configuration) and buffers registered as ``None``."""
        floats = [v for v in state_dict.values() if torch.is_tensor(v) and v.is_floating_point()]
        dtype = floats[0].dtype if floats else None
        subs = sorted((k[: -len("._extra_state")], v) for k, v in state_dict.items()
                      if k.endswith("._extra_state") and isinstance(v, dict) and v.get("class") in _REGISTRY)
        for prefix, v in sorted(subs, key=lambda kv: (kv[0].count("."), kv[0])):
            *path, last = prefix.split(".")
            parent = self
            try:
                for p in path:
                    parent = getattr(parent, p)
            except AttributeError:
                continue
            if isinstance(parent, nn.ModuleList) and last.isdigit() and int(last) == len(parent):
                parent.append(_REGISTRY[v["class"]]._from_config(v["config"], dtype))
            elif isinstance(parent, nn.Module) and not isinstance(parent, nn.ModuleList) \
                    and last not in parent._modules and getattr(parent, last, 0) is None:
                # a sub-model that fit creates (an attribute None until then)
                setattr(parent, last, _REGISTRY[v["class"]]._from_config(v["config"], dtype))
        for key, value in state_dict.items():
            if not torch.is_tensor(value):
                continue
            *path, name = key.split(".")
            mod = self
            try:
                for p in path:
                    mod = getattr(mod, p)
            except AttributeError:
                continue
            if isinstance(mod, nn.Module) and name in mod._buffers and mod._buffers[name] is None:
                mod.register_buffer(name, torch.zeros(value.shape, dtype=value.dtype, device=value.device))

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict`` with checks that name the bad key.

        Parameters
        ----------
        state_dict : dict
            Tensors by name, as returned by ``state_dict()``.
        strict : bool, default True
            Refuse missing or unexpected keys.
        assign : bool, default False
            Passed on to ``nn.Module.load_state_dict``.

        Returns
        -------
        NamedTuple
            ``nn.Module.load_state_dict``'s ``(missing_keys, unexpected_keys)``.

        Raises
        ------
        ValueError
            If a tensor holds NaN or +Inf, has a shape this model cannot take, or (``strict``) keys
            are missing or unexpected.
        """
        self._before_load(state_dict)
        own = nn.Module.state_dict(self)
        for key, value in state_dict.items():
            if not torch.is_tensor(value):
                continue
            if value.is_floating_point() and (bool(torch.isnan(value).any()) or bool(torch.isposinf(value).any())):
                raise ValueError(f"state_dict: {key!r} contains NaN or +Inf")
            mine = own.get(key)
            if mine is None or not torch.is_tensor(mine) or mine.shape == value.shape:
                continue
            if key.split(".")[-1] in self._free_shape_keys or key in self._free_shape_keys:
                self._resize(key, value)
            else:
                raise ValueError(f"state_dict: {key!r} has shape {tuple(value.shape)}, this model expects {tuple(mine.shape)}")
        if strict:
            missing = [k for k in own if k not in state_dict]
            extra = [k for k in state_dict if k not in own]
            if missing or extra:
                raise ValueError(f"state_dict: missing keys {missing}, unexpected keys {extra}")
        return nn.Module.load_state_dict(self, state_dict, strict=strict, assign=assign)

    def _resize(self, key: str, value: Tensor) -> None:
        *path, name = key.split(".")
        mod = self
        for p in path:
            mod = getattr(mod, p)
        old = getattr(mod, name)
        new = torch.zeros(value.shape, dtype=old.dtype, device=old.device)
        if isinstance(old, nn.Parameter):
            setattr(mod, name, nn.Parameter(new, requires_grad=old.requires_grad))
        else:
            mod.register_buffer(name, new)

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike) -> None:
        """Write the class name, the hyperparameters and the ``state_dict`` to ``path``.

        Parameters
        ----------
        path : str or os.PathLike
            File to write (``torch.save``).
        """
        torch.save({"format": _FORMAT, "class": type(self).__name__, "config": self._config(),
                    "state_dict": self.state_dict()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike, map_location=None):
        """Rebuild a model written by :meth:`save`.

        The file is read with ``torch.load(weights_only=True)``; the model is rebuilt from its
        hyperparameters, in the dtype (and on the device) of the stored tensors.

        Parameters
        ----------
        path : str or os.PathLike
            File written by :meth:`save` of this class.
        map_location : optional
            Passed on to ``torch.load`` (e.g. ``"cpu"``).

        Returns
        -------
        PersistentModel
            A model of this class with the stored parameters.

        Raises
        ------
        ValueError
            If the file was not written by ``save``, holds another class, or its state is invalid.
        """
        d = torch.load(path, map_location=map_location, weights_only=True)
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise ValueError(f"path: {os.fspath(path)!r} is not a file written by {cls.__name__}.save")
        if d.get("class") != cls.__name__:
            raise ValueError(f"path: the file holds a {d.get('class')}, not a {cls.__name__}")
        floats = [v for v in d["state_dict"].values() if torch.is_tensor(v) and v.is_floating_point()]
        model = cls._from_config(d["config"], floats[0].dtype if floats else None)
        if floats and floats[0].device != torch.device("cpu"):
            model = model.to(floats[0].device)
        model.load_state_dict(d["state_dict"])
        return model

    @classmethod
    def _from_config(cls, config: dict, dtype):
        return cls(**config, dtype=dtype)
