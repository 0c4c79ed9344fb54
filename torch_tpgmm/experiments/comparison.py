"""Comparison harness: TP-GMM against the thesis's baselines on the same demonstrations (Fig. 3.6).

One function, :func:`compare`, fits every method on the same demonstrations and frames and
reports, per method, the four measures of Fig. 3.6:

1. ``rms``: RMS error of the reproduction in demonstrated situations. Leave-one-out:
   each demonstration is left out in turn, the method is fitted on the others and
   reproduces the left-out situation; the error is
   ``sqrt(mean_t |x^O_t - mu^O_t|^2)`` against the left-out demonstration, averaged over
   the folds. ``rms_train`` is the same with the method fitted on all demonstrations.
2. ``loglik``: log-likelihood of the left-out demonstration under the regressed
   distributions, ``mean_t log N(x^O_t | mu^O_t, Sigma^O_t)`` (per time step, averaged over
   folds); ``loglik_train`` with the method fitted on all demonstrations.
3. ``step_us``: time per reproduction step, microseconds: the median over ``n_timing``
   runs of one batched ``regress`` over all T steps divided by T; ``latency_ms``: the
   median time of a one-step ``regress`` call (what a control loop pays per step).
4. ``score_interp`` / ``score_extrap``: task score in new situations (mean and std over
   the situations), split into interpolation (every frame's task parameters
   ``[vec(A_j), b_j]`` inside the bounding box of the demonstrated ones, enlarged by
   ``margin`` of its range) and extrapolation (the others). There is no ground-truth
   demonstration in a new situation, so the score is a distance to the *task*: at the
   steps where one frame clearly matters (its across-demonstration spread of the local
   path, in global units, is below ``dominance`` (default 0.05) times that of every other frame), the
   reproduction should follow the demonstrations' mean local path in that frame, mapped
   with the new frame: ``score = sqrt(mean_{t dominated} |mu^O_t - (A_j zbar_j(t) + b_j)^O|^2)``
   (lower is better; e.g. for ``Data02``: start from frame 1 as demonstrated and reach
   frame 2 along the demonstrated local path). ``score_mode="path"`` ignores timing: the
   distance from each expected point to the nearest point of the reproduction.

Methods are factories ``f(n_frames, n_features) -> model`` with ``fit(X, frames, lengths=)``
and ``regress(x_in, frames, input_dims, output_dims) -> (mean, cov)``; the defaults are
TP-GMM and the three Fig. 3.6 baselines (multi-streams GMR, standard PGMM, GPR with a
trajectory-models database), all with the same number of components.

Data: PbDlib's ``Data02.mat`` (4 demonstrations, 2 frames, rows time/x1/x2) and the
``taskParams*.mat`` frame sets, read by :func:`torch_tpgmm.datasets.pbdlib.load_pbdlib` from a
folder the caller names (they are not shipped with the package: a clone of the repository has
them in ``tests/data``). Run ``python -m torch_tpgmm.experiments.comparison --data tests/data``
to print the table.
"""
from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Mapping, Sequence

import torch
from torch import Tensor
from ..baselines.gpr_database import GPRTrajectoryDatabase
from ..baselines.multistream import MultiStreamGMR
from ..baselines.pgmm import PGMM
from ..baselines.parametric_hmm import ParametricHMM
from ..baselines.style_hmm import StyleHMM
from ..mixtures.tpgmm import TPGMM
from ..mixtures.frames import Frames
from ..core.validation import torch_generator
from ..core import gaussian as G
from ..datasets.pbdlib import load_pbdlib

__all__ = ["compare", "default_methods", "run_data02", "ComparisonResult",
           "interpolation_mask", "TaskReference", "THESIS_METHODS"]

#: the four methods of Fig. 3.6 (thesis 3.2, pp. 31-35), the names :func:`default_methods` gives them
THESIS_METHODS = ("TP-GMM", "multi-streams GMR", "standard PGMM", "GPR + GMM database")


# ---------------------------------------------------------------------- methods
def default_methods(n_components: int = 3, tpgmm_options: dict | None = None, include_dmp: bool = False,
                    dt: float | None = None, dmp_options: dict | None = None,
                    include_hmm: bool = False, include_refined: bool = False,
                    refine_options: dict | None = None, include_hmm_models: bool = False,
                    include_gpr_marginal_likelihood: bool = False) -> Dict[str, Callable]:
    """TP-GMM and the three Fig. 3.6 baselines (:data:`THESIS_METHODS`), each
    ``f(n_frames, n_features) -> model``, as the thesis ran them (3.2): multi-streams GMR built
    from one GMM per frame (Table 3.2), the standard PGMM (3.10, Table 3.3), and GPR with a
    trajectory-models database (Table 3.4) whose GP hyper-parameters are chosen for
    extrapolation, by leave-one-situation-out over the demonstrations
    (``GPRTrajectoryDatabase(features="raw", hyperparameters="leave_one_out")``: the task
    parameters as they are, one length-scale; time is the GMR input of its criterion). With ``include_gpr_marginal_likelihood`` also the database with marginal-likelihood
    hyper-parameters ("GPR + GMM database (marginal likelihood)").

    ``tpgmm_options``: hyperparameters of the TP-GMMs (constructor arguments of :class:`TPGMM`).

    With ``include_dmp`` (and ``dt``, the sampling period) also the DMP-based baselines of
    Ch. 2 (``ParametricDMP``, ``DMPGPR``) when their modules are present; they reproduce a
    whole trajectory without a covariance, so their log-likelihood is reported as n/a.
    With ``include_hmm`` also the multi-streams HMM approach (2.28)-(2.35)
    (``MultiStreamGMR(temporal=True)``, left-right HMMs). With ``include_refined`` also
    TP-GMM refined for reproduction after EM (:meth:`TPGMM.refine_reproduction`, time
    input in column 0, ``refine_options`` passed on). With ``include_hmm_models`` also the
    two HMM-family models of Ch. 2: the parametric HMM (2.36) and the style machine
    (2.11)-(2.13) (left-right, ``n_components`` states, time input).

    Parameters
    ----------
    n_components : int, default 3
        Number of components (states) of every method.
    tpgmm_options : dict, optional
        Constructor hyperparameters of the TP-GMM methods (e.g. ``e_step``, ``max_iter``).
    include_dmp : bool, default False
        Add ``"parametric DMP"`` and ``"DMP-GPR"`` (those whose module is present).
    dt : float, optional
        Sampling period of the demonstrations (s); required with ``include_dmp``.
    dmp_options : dict, optional
        Constructor keyword arguments of the DMP-based baselines.
    include_hmm : bool, default False
        Add ``"multi-streams HMM"``.
    include_refined : bool, default False
        Add ``"TP-GMM + reproduction refinement"``.
    refine_options : dict, optional
        Keyword arguments of :meth:`TPGMM.refine_reproduction`, over the defaults
        ``input_dims=[0]``, ``output_dims=[1..D-1]``, ``steps=20``.
    include_hmm_models : bool, default False
        Add ``"parametric HMM"`` and ``"style machine"``.
    include_gpr_marginal_likelihood : bool, default False
        Add ``"GPR + GMM database (marginal likelihood)"``.

    Returns
    -------
    dict of str to callable
        Method name -> factory ``f(n_frames, n_features) -> model``; the four
        :data:`THESIS_METHODS` first.

    Raises
    ------
    ValueError
        If ``include_dmp`` is set without ``dt``.
    """
    import importlib.util


    K = n_components
    extra = {}
    if include_hmm:
        extra["multi-streams HMM"] = lambda P, D: MultiStreamGMR(K, P, D, temporal=True)
    if include_hmm_models:

        extra["parametric HMM"] = lambda P, D: ParametricHMM(K, P, D)
        extra["style machine"] = lambda P, D: StyleHMM(K, P, D)
    if include_dmp:
        if dt is None:
            raise ValueError("dt: the DMP-based baselines need the sampling period")
        for name, mod, cls in (("parametric DMP", "torch_tpgmm.baselines.parametric_dmp", "ParametricDMP"),
                               ("DMP-GPR", "torch_tpgmm.baselines.dmp_gpr", "DMPGPR")):
            if importlib.util.find_spec(mod) is not None:
                extra[name] = (lambda mod=mod, cls=cls: lambda P, D: _RolloutAdapter(
                    getattr(importlib.import_module(mod), cls), P, D, dt, dmp_options or {}))()

    def tpgmm(P, D):

        return _TPGMMAdapter(TPGMM(K, P, D, **(tpgmm_options or {})))

    if include_refined:
        def tpgmm_refined(P, D):

            refine = {"input_dims": [0], "output_dims": list(range(1, D)), "steps": 20, **(refine_options or {})}
            return _TPGMMAdapter(TPGMM(K, P, D, **(tpgmm_options or {})), refine)

        extra = {"TP-GMM + reproduction refinement": tpgmm_refined, **extra}

    if include_gpr_marginal_likelihood:
        extra = {"GPR + GMM database (marginal likelihood)": lambda P, D: GPRTrajectoryDatabase(K, P, D), **extra}
    return {
        "TP-GMM": tpgmm,
        "multi-streams GMR": lambda P, D: MultiStreamGMR(K, P, D),
        "standard PGMM": lambda P, D: PGMM(K, P, D),
        "GPR + GMM database": lambda P, D: GPRTrajectoryDatabase(K, P, D, features="raw", hyperparameters="leave_one_out"),
        **extra,
    }


class _RolloutAdapter:
    """Gives a DMP-based baseline (``fit(X, frames, *, lengths, dt)``, ``rollout(frames, n_steps, dt)``)
    the ``regress`` call of the harness: the mean is the rolled-out trajectory (its output
    columns), the covariance is None."""

    def __init__(self, cls, P, D, dt, options):
        import inspect

        params = inspect.signature(cls).parameters
        opts = dict(options)
        if "n_frames" in params:
            opts.setdefault("n_frames", P)
        if "n_features" in params:
            opts.setdefault("n_features", D)
        self.model, self.dt, self.D = cls(**opts), dt, D

    def set_params(self, **params):
        self.model.set_params(**params)
        return self

    def fit(self, X, frames, *, lengths=None):
        self.model.fit(X, frames, lengths=lengths, dt=self.dt)
        return self

    def regress(self, x_in, frames, input_dims, output_dims):
        y = self.model.rollout(frames, x_in.shape[0], self.dt)
        y = torch.as_tensor(y)
        if y.shape[-1] == self.D:
            y = y[..., list(output_dims)]
        return y, None


class _TPGMMAdapter:
    """``tg.TPGMM`` with, after EM, :meth:`TPGMM.refine_reproduction` with the options ``refine``
    (none: plain EM)."""

    def __init__(self, model, refine: dict | None = None):
        self.model, self.refine = model, refine

    def set_params(self, **params):
        self.model.set_params(**params)
        return self

    def fit(self, X, frames, *, lengths=None):
        self.model.fit(X, frames, lengths=lengths)
        if self.refine is not None:
            self.model.refine_reproduction(X, frames, lengths=lengths, **self.refine)
        return self

    def regress(self, x_in, frames, input_dims, output_dims):
        return self.model.regress(x_in, frames, input_dims, output_dims)


def _make_frames(A: Tensor, b: Tensor):
    try:

        return Frames(A, b)
    except ImportError:  # pragma: no cover - the core is always there in a release
        from types import SimpleNamespace

        return SimpleNamespace(A=A, b=b, mask=None)


# ---------------------------------------------------------------------- task score
def interpolation_mask(A_new: Tensor, b_new: Tensor, A_demo: Tensor, b_demo: Tensor, margin: float = 0.1) -> Tensor:
    """True where a new frame set lies inside the demonstrated task-parameter box.

    Per frame, ``q_j = [vec(A_j), b_j]`` must lie in ``[min - m, max + m]`` coordinate-wise
    (min and max over the demonstrations) with ``m = margin * (max - min) + 1e-9``.

    Parameters
    ----------
    A_new : Tensor (S, P, D, D)
        Frame matrices of the ``S`` new situations.
    b_new : Tensor (S, P, D)
        Frame origins of the new situations.
    A_demo : Tensor (M, P, D, D)
        Frame matrices of the ``M`` demonstrations.
    b_demo : Tensor (M, P, D)
        Frame origins of the demonstrations.
    margin : float, default 0.1
        Enlargement of the box on each side, as a fraction of its range per coordinate.

    Returns
    -------
    Tensor (S,) bool
        True where every frame of the situation lies in the box (interpolation).
    """
    q_new = torch.cat([A_new.flatten(-2), b_new], -1)  # (S, P, q_j)
    q_demo = torch.cat([A_demo.flatten(-2), b_demo], -1)
    lo, hi = q_demo.amin(0), q_demo.amax(0)
    m = margin * (hi - lo) + 1e-9
    return ((q_new >= lo - m) & (q_new <= hi + m)).all(-1).all(-1)


@dataclass
class TaskReference:
    """The demonstrations' mean local path in each frame and where each frame dominates.

    Attributes
    ----------
    local_mean : Tensor (P, T, D)
        Mean over demonstrations of ``A_j^{-1} (x_t - b_j)``.
    spread : Tensor (P, T)
        Across-demonstration spread of the local path mapped to global units, on the output
        dimensions: mean over demonstrations of ``|(A_j (z_j(t) - zbar_j(t)))^O|^2``, i.e.
        ``trace(A_j C_j(t) A_j^T)`` restricted to the outputs, ``C_j`` the local covariance.
    dominant : Tensor (T,) long
        The frame that matters at each step, or -1 if none clearly does.
    output_dims : sequence of int
        The ``Do`` output dimensions the reference is scored on.
    """

    local_mean: Tensor
    spread: Tensor
    dominant: Tensor
    output_dims: Sequence[int]

    @classmethod
    def from_demos(cls, demos: Sequence[Tensor], A: Tensor, b: Tensor, output_dims: Sequence[int],
                   dominance: float = 0.05) -> "TaskReference":
        """The reference of time-aligned demonstrations and their frames (constant along each).

        A frame dominates step t when its spread is below ``dominance`` times the next smallest
        (with one frame, that frame dominates every step).

        Parameters
        ----------
        demos : sequence of Tensor (T, D)
            The ``M`` demonstrations, all of the same length ``T``.
        A : Tensor (M, P, D, D)
            Frame matrices of each demonstration.
        b : Tensor (M, P, D)
            Frame origins of each demonstration.
        output_dims : sequence of int
            The ``Do`` output dimensions.
        dominance : float, default 0.05
            Ratio of the smallest to the next smallest spread below which a frame dominates.

        Returns
        -------
        TaskReference

        Raises
        ------
        ValueError
            If the demonstrations do not all have the same length.
        """
        T = demos[0].shape[0]
        if any(d.shape[0] != T for d in demos):
            raise ValueError("demos: the task reference needs time-aligned demonstrations of equal length")
        X = torch.stack(list(demos))  # (M, T, D)
        Z = torch.linalg.solve(A.unsqueeze(1), (X.unsqueeze(2) - b.unsqueeze(1)).unsqueeze(-1)).squeeze(-1)  # (M, T, P, D)
        zbar = Z.mean(0)  # (T, P, D)
        dev = Z - zbar  # (M, T, P, D)
        o = list(output_dims)
        g = (A.unsqueeze(1) @ dev.unsqueeze(-1)).squeeze(-1)[..., o]  # global-unit deviations (M, T, P, Do)
        spread = g.pow(2).sum(-1).mean(0).transpose(0, 1)  # (P, T)
        P = spread.shape[0]
        dom = torch.full((T,), -1, dtype=torch.long)
        best = spread.argmin(0)
        if P == 1:
            dom = best
        else:
            srt = spread.sort(0).values
            clear = srt[0] < dominance * srt[1]
            dom = torch.where(clear, best, dom)
        return cls(local_mean=zbar.transpose(0, 1), spread=spread, dominant=dom, output_dims=o)

    def expected(self, A: Tensor, b: Tensor) -> Tensor:
        """Expected output path under new frames: the dominant frame's mean local path, mapped with it.

        Parameters
        ----------
        A : Tensor (P, D, D)
            New frame matrices.
        b : Tensor (P, D)
            New frame origins.

        Returns
        -------
        Tensor (T, Do)
            ``(A_j zbar_j(t) + b_j)^O`` with ``j`` the dominant frame at ``t``; NaN where no frame
            dominates.
        """
        g = (A.unsqueeze(1) @ self.local_mean.unsqueeze(-1)).squeeze(-1) + b.unsqueeze(1)  # (P, T, D)
        g = g[..., list(self.output_dims)]
        T = g.shape[1]
        idx = self.dominant.clamp_min(0)
        out = g[idx, torch.arange(T)]
        return torch.where((self.dominant >= 0).unsqueeze(-1), out, torch.full_like(out, float("nan")))

    def score(self, mean: Tensor, A: Tensor, b: Tensor, mode: str = "time") -> float:
        """RMS distance to the expected path over the dominated steps (lower is better).

        mode ``"time"``: ``|mu_t - r_t|`` at the same step (position *and* timing count);
        ``"path"``: ``min_s |mu_s - r_t|``, the distance from each expected point to the
        reproduced path (timing ignored: "does it go where the task requires").

        Parameters
        ----------
        mean : Tensor (T', Do)
            The reproduced output path (``T' = T`` for ``mode="time"``).
        A : Tensor (P, D, D)
            Frame matrices of the situation.
        b : Tensor (P, D)
            Frame origins of the situation.
        mode : {"time", "path"}, default "time"
            Distance at the same step, or to the nearest reproduced point.

        Returns
        -------
        float
            The RMS distance (output units); NaN if no step is dominated.

        Raises
        ------
        ValueError
            If ``mode`` is neither ``"time"`` nor ``"path"``.
        """
        if mode not in ("time", "path"):
            raise ValueError(f"mode: expected 'time' or 'path', got {mode!r}")
        ref = self.expected(A.to(mean.dtype), b.to(mean.dtype))
        ok = ~torch.isnan(ref[:, 0])
        if mode == "time":
            return float((mean[ok] - ref[ok]).pow(2).sum(-1).mean().sqrt())
        d = torch.cdist(ref[ok], mean).amin(-1)
        return float(d.pow(2).mean().sqrt())


# ---------------------------------------------------------------------- harness
@dataclass
class ComparisonResult:
    """The measures of :func:`compare`, one row per method.

    Attributes
    ----------
    rows : list of dict
        One dict per method: ``"method"``; the measures of the module docstring ``"rms"``,
        ``"rms_train"``, ``"loglik"``, ``"loglik_train"``, ``"step_us"``, ``"latency_ms"``,
        ``"score_interp"`` / ``"score_extrap"`` with their ``"_std"`` (when new situations were
        given) and ``"scores"`` (per new situation); ``"errors"`` (the messages of what raised) and
        ``"seconds"`` (wall-clock time of the method). A measure that could not be taken is NaN.
    n_interp : int, default 0
        Number of new situations inside the demonstrated task-parameter box.
    n_extrap : int, default 0
        Number of new situations outside it.
    demo_score : float, default NaN
        The demonstrations' own task score in their situations (calibration).
    """

    rows: list = field(default_factory=list)
    n_interp: int = 0
    n_extrap: int = 0
    demo_score: float = float("nan")  # the demonstrations' own task score in their situations (calibration)

    def table(self, fmt: str = "markdown") -> str:
        """The rows as a Markdown table (task scores as ``mean ± std``, NaN as ``n/a``).

        Parameters
        ----------
        fmt : str, default "markdown"
            The table format; only Markdown is written (the value is not read).

        Returns
        -------
        str
            The table, followed by the demonstrations' own score when it is known.
        """
        cols = [("method", "method", "{}"), ("rms", "RMS LOO", "{:.4f}"), ("rms_train", "RMS train", "{:.4f}"),
                ("loglik", "loglik LOO", "{:.2f}"), ("loglik_train", "loglik train", "{:.2f}"),
                ("step_us", "us/step (batched)", "{:.1f}"), ("latency_ms", "ms/step (1-step call)", "{:.3f}"),
                ("score_interp", f"task interp (n={self.n_interp})", "{:.4f}"),
                ("score_extrap", f"task extrap (n={self.n_extrap})", "{:.4f}")]
        head = "| " + " | ".join(c[1] for c in cols) + " |"
        sep = "|" + "|".join("---" for _ in cols) + "|"
        lines = [head, sep]
        for r in self.rows:
            cells = []
            for key, _, f in cols:
                v = r.get(key)
                if key.startswith("score") and v is not None and not (isinstance(v, float) and math.isnan(v)):
                    sd = r.get(key + "_std", float("nan"))
                    cells.append(f"{v:.4f} ± {sd:.4f}")
                elif isinstance(v, float) and math.isnan(v):
                    cells.append("n/a")
                else:
                    cells.append(f.format(v) if v is not None else "n/a")
            lines.append("| " + " | ".join(cells) + " |")
        if not math.isnan(self.demo_score):
            lines.append(f"\n(task score of the demonstrations themselves in their own situations: {self.demo_score:.4f})")
        return "\n".join(lines)


def _gauss_loglik(x: Tensor, mean: Tensor, cov: Tensor | None) -> float:

    if cov is None:
        return float("nan")
    L, info = torch.linalg.cholesky_ex(G.symmetrize(cov))
    if bool((info != 0).any()):
        return float("nan")
    return float(G.log_prob(x, mean, L).mean())


def _median_time(fn, n: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(max(n, 1)):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def compare(
    demos: Sequence[Tensor],
    A: Tensor,
    b: Tensor,
    new_A: Tensor | None = None,
    new_b: Tensor | None = None,
    methods: Mapping[str, Callable] | None = None,
    input_dims: Sequence[int] = (0,),
    output_dims: Sequence[int] | None = None,
    n_components: int = 3,
    n_timing: int = 5,
    margin: float = 0.1,
    dominance: float = 0.05,
    leave_one_out: bool = True,
    score_mode: str = "time",
    verbose: bool = False,
) -> ComparisonResult:
    """Fit every method on the same demonstrations and measure the four Fig. 3.6 criteria.

    demos: M demonstrations ``X_m (T, D)`` (time-aligned, equal length), A (M, P, D, D),
    b (M, P, D): the frames of each demonstration (constant along it); new_A (S, P, D, D),
    new_b (S, P, D): new situations (optional). ``methods``: name -> factory (default
    :func:`default_methods` with ``n_components``). Input = ``input_dims`` (time), output
    = the others. A method that raises gets NaN in the affected measures and its error in
    ``row["errors"]``. ``score_mode``: "time" or "path" (see :meth:`TaskReference.score`).

    Parameters
    ----------
    demos : sequence of Tensor (T, D)
        The ``M >= 2`` demonstrations, time-aligned and of equal length.
    A : Tensor (M, P, D, D)
        Frame matrices of each demonstration (constant along it).
    b : Tensor (M, P, D)
        Frame origins of each demonstration.
    new_A : Tensor (S, P, D, D), optional
        Frame matrices of new situations (task score 4 is taken only with them).
    new_b : Tensor (S, P, D), optional
        Frame origins of the new situations (required with ``new_A``).
    methods : mapping of str to callable, optional
        Name -> factory ``f(n_frames, n_features) -> model``; ``default_methods(n_components)`` if None.
    input_dims : sequence of int, default (0,)
        The input dimensions (time).
    output_dims : sequence of int, optional
        The ``Do`` output dimensions; all the others if None.
    n_components : int, default 3
        Number of components of the default methods (not read when ``methods`` is given).
    n_timing : int, default 5
        Number of timed runs (after one warm-up) whose median gives ``step_us`` and ``latency_ms``.
    margin : float, default 0.1
        Enlargement of the interpolation box (:func:`interpolation_mask`).
    dominance : float, default 0.05
        When a frame dominates a step (:meth:`TaskReference.from_demos`).
    leave_one_out : bool, default True
        Take the leave-one-out measures ``rms`` and ``loglik`` (NaN otherwise).
    score_mode : {"time", "path"}, default "time"
        How the task score is measured.
    verbose : bool, default False
        Print one line per method (time, first errors).

    Returns
    -------
    ComparisonResult

    Raises
    ------
    ValueError
        If there are fewer than two demonstrations, ``score_mode`` is not ``"time"`` or
        ``"path"``, ``A`` or ``b`` does not have one frame set per demonstration (named ``A``), or
        the demonstrations differ in length (named ``demos``).
    """
    demos = [torch.as_tensor(d) for d in demos]
    M = len(demos)
    if M < 2:
        raise ValueError("demos: need at least two demonstrations")
    if score_mode not in ("time", "path"):
        raise ValueError(f"score_mode: expected 'time' or 'path', got {score_mode!r}")
    D = demos[0].shape[-1]
    if A.shape[0] != M or b.shape[0] != M:
        raise ValueError(f"A: expected one frame set per demonstration ({M}), got {tuple(A.shape)}")
    P = A.shape[1]
    i = list(input_dims)
    o = list(output_dims) if output_dims is not None else [d for d in range(D) if d not in i]
    methods = dict(methods) if methods is not None else default_methods(n_components)
    dtype = demos[0].dtype
    A, b = A.to(dtype), b.to(dtype)
    lengths = [d.shape[0] for d in demos]
    ref = TaskReference.from_demos(demos, A, b, o, dominance=dominance)
    result = ComparisonResult()
    if all(d.shape[0] == lengths[0] for d in demos):
        result.demo_score = statistics.fmean(ref.score(demos[m][:, o], A[m], b[m], mode=score_mode) for m in range(M))
    interp = None
    if (new_A is None) != (new_b is None):
        raise ValueError("new_A, new_b: give both the new situations' frame matrices and origins, or neither")
    if new_A is not None:
        new_A, new_b = new_A.to(dtype), new_b.to(dtype)
        interp = interpolation_mask(new_A, new_b, A, b, margin=margin)
        result.n_interp, result.n_extrap = int(interp.sum()), int((~interp).sum())

    def fit(factory, idx):
        X = torch.cat([demos[m] for m in idx])
        Af = torch.cat([A[m].expand(lengths[m], P, D, D) for m in idx])
        bf = torch.cat([b[m].expand(lengths[m], P, D) for m in idx])
        model = factory(P, D)
        model.fit(X, _make_frames(Af, bf), lengths=[lengths[m] for m in idx])
        return model

    def reproduce(model, Am, bm, T, x_in):
        with torch.no_grad():
            return model.regress(x_in, _make_frames(Am, bm), i, o)

    def demo_scores(model, m):
        """RMS error and Gaussian log-likelihood of ``model``'s reproduction of demonstration ``m``."""
        X = demos[m]
        mean, cov = reproduce(model, A[m], b[m], X.shape[0], X[:, i])
        return float((mean - X[:, o]).pow(2).sum(-1).mean().sqrt()), _gauss_loglik(X[:, o], mean, cov)

    for name, factory in methods.items():
        row = {"method": name, "errors": []}
        t0 = time.perf_counter()
        # 1-2: leave-one-out
        rms, ll = [], []
        if leave_one_out:
            for m in range(M):
                try:
                    r, lg = demo_scores(fit(factory, [k for k in range(M) if k != m]), m)
                    rms.append(r)
                    ll.append(lg)
                except Exception as exc:  # a method failing is a result, not a crash
                    row["errors"].append(f"LOO fold {m}: {type(exc).__name__}: {exc}")
                    rms.append(float("nan"))
                    ll.append(float("nan"))
        row["rms"] = statistics.fmean(rms) if rms else float("nan")
        row["loglik"] = statistics.fmean(ll) if ll else float("nan")
        # fitted on all demonstrations
        try:
            model = fit(factory, list(range(M)))
        except Exception as exc:
            row["errors"].append(f"fit on all: {type(exc).__name__}: {exc}")
            model = None
        rt, lt = [], []
        if model is not None:
            for m in range(M):
                try:
                    r, lg = demo_scores(model, m)
                    rt.append(r)
                    lt.append(lg)
                except Exception as exc:
                    row["errors"].append(f"train situation {m}: {type(exc).__name__}: {exc}")
            # 3: timing
            try:
                X = demos[0]
                x_in = X[:, i].contiguous()
                T = X.shape[0]
                row["step_us"] = 1e6 * _median_time(lambda: reproduce(model, A[0], b[0], T, x_in), n_timing) / T
                x1 = x_in[:1].contiguous()
                row["latency_ms"] = 1e3 * _median_time(lambda: reproduce(model, A[0], b[0], 1, x1), n_timing)
            except Exception as exc:
                row["errors"].append(f"timing: {type(exc).__name__}: {exc}")
            # 4: new situations
            if new_A is not None:
                x_in = demos[0][:, i]
                scores = []
                for s in range(new_A.shape[0]):
                    try:
                        mean, _ = reproduce(model, new_A[s], new_b[s], x_in.shape[0], x_in)
                        scores.append(ref.score(mean, new_A[s], new_b[s], mode=score_mode))
                    except Exception as exc:
                        row["errors"].append(f"new situation {s}: {type(exc).__name__}: {exc}")
                        scores.append(float("nan"))
                sc = torch.tensor(scores, dtype=torch.float64)
                for key, sel in (("score_interp", interp), ("score_extrap", ~interp)):
                    v = sc[sel]
                    row[key] = float(v.mean()) if v.numel() else float("nan")
                    row[key + "_std"] = float(v.std(correction=0)) if v.numel() else float("nan")
                row["scores"] = scores
        row["rms_train"] = statistics.fmean(rt) if rt else float("nan")
        row["loglik_train"] = statistics.fmean(lt) if lt else float("nan")
        row.setdefault("step_us", float("nan"))
        row.setdefault("latency_ms", float("nan"))
        row.setdefault("score_interp", float("nan"))
        row.setdefault("score_extrap", float("nan"))
        row["seconds"] = time.perf_counter() - t0
        if verbose:
            print(f"{name}: {row['seconds']:.1f} s, errors: {row['errors'][:2]}", flush=True)
        result.rows.append(row)
    return result


def run_data02(folder: Path, n_components: int = 3, n_timing: int = 5,
               methods: Mapping[str, Callable] | None = None, new_files: Sequence[str] = ("taskParams2", "taskParams3"),
               include_dmp: bool = False, include_hmm: bool = False, score_mode: str = "time",
               verbose: bool = False, include_refined: bool = False,
               include_hmm_models: bool = False, include_gpr_marginal_likelihood: bool = False) -> ComparisonResult:
    """The harness on PbDlib's ``Data02.mat`` with the new frames of ``new_files``.

    ``folder``: holds ``pbdlib-matlab/Data02.mat`` and ``taskParams*.mat`` (or the files
    themselves), e.g. a clone's ``tests/data``; :func:`~torch_tpgmm.datasets.pbdlib.load_pbdlib`
    raises ``FileNotFoundError`` naming it when they are not there.

    Parameters
    ----------
    folder : path-like
        Folder holding the data files.
    n_components : int, default 3
        Number of components of the default methods (not read when ``methods`` is given).
    n_timing : int, default 5
        Number of timed runs per timing measure (:func:`compare`).
    methods : mapping of str to callable, optional
        Name -> factory; if None, :func:`default_methods` with the ``include_*`` options and
        ``dt`` read from the data's time column (the ``include_*`` options are not read otherwise).
    new_files : sequence of str, default ("taskParams2", "taskParams3")
        The frame-set files of the new situations (those not found are skipped).
    include_dmp : bool, default False
        See :func:`default_methods`.
    include_hmm : bool, default False
        See :func:`default_methods`.
    score_mode : {"time", "path"}, default "time"
        See :func:`compare`.
    verbose : bool, default False
        Print one line per method.
    include_refined : bool, default False
        See :func:`default_methods`.
    include_hmm_models : bool, default False
        See :func:`default_methods`.
    include_gpr_marginal_likelihood : bool, default False
        See :func:`default_methods`.

    Returns
    -------
    ComparisonResult

    Raises
    ------
    FileNotFoundError
        If the data files are not in ``folder``.
    """
    data = load_pbdlib("Data02", folder)
    if methods is None:
        t = data["demos"][0][:, 0]
        methods = default_methods(n_components, include_dmp=include_dmp, dt=float(t[1] - t[0]),
                                  include_hmm=include_hmm, include_refined=include_refined,
                                  include_hmm_models=include_hmm_models,
                                  include_gpr_marginal_likelihood=include_gpr_marginal_likelihood)
    pairs = [data["new"][f] for f in new_files if f in data["new"]]
    new_A = torch.cat([p[0] for p in pairs]) if pairs else None
    new_b = torch.cat([p[1] for p in pairs]) if pairs else None
    return compare(data["demos"], data["A"], data["b"], new_A, new_b, methods=methods,
                   n_components=n_components, n_timing=n_timing, score_mode=score_mode, verbose=verbose)


def step_time_vs_frames(n_frames: Sequence[int] = (2, 3, 4, 5, 6), n_components: int = 3, T: int = 200,
                        M: int = 4, n_timing: int = 7, random_state=0, dtype=torch.float64) -> list:
    """Time per reproduction step of TP-GMM and multi-streams GMR against the number of frames.

    Synthetic time-driven demonstrations (D = 3: time and a 2-D position) with P random
    frames ``A = blockdiag(1, s R)``, ``b = (0, p)``; both models fitted with ``n_components``
    and timed on one batched reproduction of T steps (median of ``n_timing`` runs).

    Parameters
    ----------
    n_frames : sequence of int, default (2, 3, 4, 5, 6)
        The numbers of frames ``P`` timed.
    n_components : int, default 3
        Components of both models.
    T : int, default 200
        Time steps per demonstration and per reproduction.
    M : int, default 4
        Number of demonstrations.
    n_timing : int, default 7
        Timed runs (after one warm-up) per measure.
    random_state : None, int or torch.Generator, default 0
        The synthetic frames and noise (:func:`~torch_tpgmm.core.validation.torch_generator`: an int
        draws the same data at every call, a generator is used as it is and advances).
    dtype : torch.dtype, default torch.float64

    Returns
    -------
    list of dict
        One row per ``P``: ``{"P", "tpgmm_us", "multistream_us", "ratio"}`` (microseconds per
        step; ratio = TP-GMM / multi-streams).

    Raises
    ------
    ValueError
        Naming ``random_state`` when not one of the above.
    """
    g = torch_generator(random_state)
    t = torch.linspace(0, 1, T, dtype=dtype)
    rows = []
    for P in n_frames:
        ang = torch.rand(M, P, generator=g, dtype=dtype) * 6.28
        c, s_ = torch.cos(ang), torch.sin(ang)
        A = torch.zeros(M, P, 3, 3, dtype=dtype)
        A[..., 0, 0] = 1
        A[..., 1, 1], A[..., 1, 2], A[..., 2, 1], A[..., 2, 2] = c, -s_, s_, c
        A[..., 1:, 1:] *= 0.5 + torch.rand(M, P, 1, 1, generator=g, dtype=dtype)
        b = torch.zeros(M, P, 3, dtype=dtype)
        b[..., 1:] = torch.rand(M, P, 2, generator=g, dtype=dtype) * 4 - 2
        # the path visits the frame origins in turn
        w = torch.softmax(-((t[:, None] - torch.linspace(0, 1, P, dtype=dtype)) ** 2) * 4 * P * P, -1)  # (T, P)
        x = torch.einsum("tp,mpd->mtd", w, b[..., 1:]) + 0.05 * torch.randn(M, T, 2, generator=g, dtype=dtype)
        X = torch.cat([t.expand(M, T)[..., None], x], -1).reshape(-1, 3)
        Af, bf = A.repeat_interleave(T, 0), b.repeat_interleave(T, 0)
        fr = _make_frames(Af, bf)
        tp = TPGMM(n_components, P, 3).fit(X, fr, lengths=[T] * M)
        ms = MultiStreamGMR(n_components, P, 3).fit(X, fr, lengths=[T] * M)
        f0 = _make_frames(A[0], b[0])
        x_in = t[:, None]
        with torch.no_grad():
            tt = _median_time(lambda: tp.regress(x_in, f0, [0], [1, 2]), n_timing) / T
            tm = _median_time(lambda: ms.regress(x_in, f0, [0], [1, 2]), n_timing) / T
        rows.append({"P": P, "tpgmm_us": 1e6 * tt, "multistream_us": 1e6 * tm, "ratio": tt / tm})
    return rows


def main(argv: Sequence[str] | None = None) -> None:  # pragma: no cover - CLI
    """The command line: :func:`run_data02` on ``--data``, printing the table and each method's first error.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (``sys.argv[1:]`` if None); ``--help`` lists them.
    """
    import argparse

    ap = argparse.ArgumentParser(description="Fig. 3.6 comparison on PbDlib Data02.mat")
    ap.add_argument("--data", type=Path, required=True,
                    help="folder with pbdlib-matlab/Data02.mat and taskParams*.mat (a clone's tests/data)")
    ap.add_argument("--components", type=int, default=3)
    ap.add_argument("--timing-runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--score", choices=("time", "path"), default="time", help="task score: time-indexed or path distance")
    ap.add_argument("--hmm", action="store_true", help="also the multi-streams HMM approach (2.28)-(2.35)")
    ap.add_argument("--dmp", action="store_true", help="also the DMP-based baselines (if present)")
    ap.add_argument("--hmm-models", action="store_true",
                    help="also the parametric HMM (2.36) and the style machine (2.11)-(2.13)")
    ap.add_argument("--refined", action="store_true", help="also TP-GMM refined for reproduction after EM")
    ap.add_argument("--gpr-marginal-likelihood", action="store_true",
                    help="also the GPR database with marginal-likelihood GP hyper-parameters")
    ap.add_argument("--frames-timing", action="store_true", help="also TP-GMM vs multi-streams time per step for P = 2..6")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    res = run_data02(args.data, args.components, args.timing_runs, include_dmp=args.dmp, include_hmm=args.hmm, score_mode=args.score, verbose=args.verbose,
                     include_refined=args.refined, include_hmm_models=args.hmm_models,
                     include_gpr_marginal_likelihood=args.gpr_marginal_likelihood)
    print(res.table())
    for r in res.rows:
        if r["errors"]:
            print(f"{r['method']}: {len(r['errors'])} error(s), first: {r['errors'][0]}")
    if args.frames_timing:
        print("\n| P | TP-GMM us/step | multi-streams us/step | ratio TP-GMM/multi-streams |\n|---|---|---|---|")
        for r in step_time_vs_frames(n_components=args.components, n_timing=args.timing_runs):
            print(f"| {r['P']} | {r['tpgmm_us']:.2f} | {r['multistream_us']:.2f} | {r['ratio']:.2f} |")


if __name__ == "__main__":  # pragma: no cover
    main()
