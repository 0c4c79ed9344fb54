"""Baum-Welch from sufficient statistics summed over chunks of whole sequences and over ranks.

The HMM's E-step (2.4)-(2.7) runs along each sequence, so a chunk (or a rank's shard) holds whole
sequences; what reaches the M-step (2.8)-(2.10) are sums over sequences and datapoints:

    C_ij = sum_m sum_t xi_{m,t}(i, j)        (2.6), reduced in log space: log sum_r exp(log C^(r)),
    g_i = sum_m gamma_{m,1}(i),   N_i = sum_{m,t} gamma_{m,t}(i),   S1_i = sum_{m,t} gamma_{m,t}(i) x_{m,t},

the residual sums of (2.10) by a second pass (as the in-memory M-step, which is two-pass), the
summed log-likelihood (2.3) and the numbers of datapoints and sequences. The log-space reduction
of ``C`` is ``m + log sum_r exp(log C^(r) - m)`` with ``m`` the elementwise maximum
(:meth:`~torch_tpgmm.mixtures.distributed.LocalReducer.logsumexp`), so no count underflows.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from ..core import gaussian as G
from ..mixtures.gmm import _two_pass_covariances
from ..mixtures.statistics import GMMStatistics, _as_tensor, moments_m_step
from .hmm import _pad_sequences, e_step, transition_m_step

__all__ = ["HMMStatistics"]


class HMMStatistics(GMMStatistics):
    """:class:`~torch_tpgmm.baselines.HMM` Baum-Welch from summed statistics (module docstring).
    A chunk is ``(X (n, D), lengths)`` (or ``X`` alone: one sequence)."""

    def _check_chunk(self, raw):
        X, lengths = (raw if isinstance(raw, (tuple, list)) else (raw, None))
        Xp, mask, lens = _pad_sequences(_as_tensor(X, "X"), lengths, self.model.n_features)
        Xflat = Xp[mask]
        return SimpleNamespace(X=Xflat, Xp=Xp, mask=mask, n=Xflat.shape[0], lengths=lens, dtype=Xp.dtype,
                               device=Xp.device)

    def _finish_summary(self, parts):
        super()._finish_summary(parts)
        self.shift = torch.zeros_like(self.shift)  # Baum-Welch runs on the data as they are (two-pass M-step)
        self.one_pass = self.quadratic = False
        n_seq = sum(len(lg) for lg in self._lengths_seen)
        self.M = sum(int(v) for v in self.reducer.objects(n_seq))

    def _summary(self, ch):
        self._lengths_seen = getattr(self, "_lengths_seen", []) + [ch.lengths]
        return super()._summary(ch)

    def _prepare_chunk(self, ch):
        return SimpleNamespace(Xp=ch.Xp, mask=ch.mask, Xc=ch.X, X=ch.X, n=ch.n, lengths=ch.lengths, dtype=ch.dtype,
                               device=ch.device)

    def _em_initial(self, state, generator):
        self._summarise_once()
        # (2.9)-(2.10) from the initialiser's responsibilities; the chain from N and M
        _, mu, L = super()._em_initial(state, generator)
        fk = dict(dtype=self.dtype, device=self.device)
        return (*self.model._initial_chain(self.N, self.M, fk), mu, L)

    def _em_current(self, state):
        self._summarise_once()
        m, kw = self.model, dict(dtype=self.dtype, device=self.device)
        return tuple(t.to(**kw).clone() for t in (m.log_init, m.log_transitions, m.means, m.scale_tril))

    def _posteriors(self, c, params):
        """One chunk's E-step (2.4)-(2.7): gamma (n, K) of its datapoints, log C (K, K), sum_m gamma_{m,1}, sum log P."""
        log_pi, log_T, mu, L = params
        gamma, log_C, _, ll = e_step(log_pi, log_T, G.component_log_prob(c.Xp, mu, L), c.mask)  # (2.4)-(2.7)
        return gamma[c.mask], log_C, gamma[:, 0].sum(0), ll.sum()

    def _em_e_step(self, state, params):
        self._kept = {}
        K, D = self.n_components, self.model.n_features
        z = lambda *s: torch.zeros(*s, dtype=self.dtype, device=self.device)  # noqa: E731
        ll, g0, nk, S1 = z(()), z(K), z(K), z(K, D)
        log_C = torch.full((K, K), -math.inf, dtype=self.dtype, device=self.device)
        for i, c in self._chunks():
            R, lc, g, l = self._posteriors(c, params)
            if self.cache:
                self._kept[i] = R
            ll, g0, nk, S1 = ll + l, g0 + g, nk + R.sum(0), S1 + R.t() @ c.X
            log_C = torch.logaddexp(log_C, lc)
        ll, g0, nk, S1 = self.reducer.sum(ll, g0, nk, S1)
        log_C = self.reducer.logsumexp(log_C)
        return ll / self.N, (params, (log_C, g0, nk, S1))

    def _em_m_step(self, state, stats):
        params, (log_C, g0, nk, S1) = stats
        log_T = params[1]
        kept = self._kept
        new_T = transition_m_step(log_C, log_T, self.model._allowed(self.device))  # (2.8)
        log_pi = (g0 / self.M).log()

        def residual(mu):
            def residual(i, c):
                R = kept[i] if i in kept else self._posteriors(c, params)[0]
                return (_two_pass_covariances(c.X, mu, R.t(), torch.ones_like(R[0])),)
            return self._pass(residual)[0]

        # (2.9)-(2.10)
        mu, L = moments_m_step(nk, S1, None, self.model.reg_covar, "full", residual)
        return log_pi, new_T, mu, L

    def _em_store(self, state, params) -> None:
        m = self.model
        for buf, v in zip((m.log_init, m.log_transitions, m.means, m.scale_tril), params):
            buf.copy_(v)
