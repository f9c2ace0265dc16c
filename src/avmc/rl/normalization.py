"""Observation and reward normalisation: SB3's VecNormalize, its per-step arithmetic lean.

SB3's ``VecNormalize.step_wait`` cost ~190 us per step of 8 envs here, beside ~250 us for
the eight steps of the simulated arm (docs/training.md, "The learner"): some sixty small NumPy
calls, each slow between the simulator's work (the observations' running moments alone
~60 us). :class:`LeanVecNormalize` does the observations' moments and normalisation in one
numba kernel and the returns' moments and the reward's scaling in another (~30 us together),
with SB3's arithmetic in SB3's order: ``np.mean`` and ``np.var`` over axis 0 add the rows in
turn, a 1-D array is summed by NumPy's pairwise sum, then
``RunningMeanStd.update_from_moments`` and ``np.clip`` operation by operation. Its numbers are
SB3's bit for bit (tests/test_normalization.py). Its files are plain VecNormalize pickles:
``VecNormalize.load`` reads them without avmc, and :meth:`LeanVecNormalize.load` reads any
VecNormalize file.
"""

from __future__ import annotations

import inspect
import pickle

import numpy as np
from numba import njit
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from avmc.rl.unpickling import read_vec_normalize

__all__ = ["LeanVecNormalize", "normalize_observations", "normalize_rewards"]


@njit(cache=True)
def _normalize_kernel(obs, mean, var, count, update, epsilon, clip, out
                      ):  # pragma: no cover - numba
    n, d = obs.shape
    if update:
        total = count + n
        for j in range(d):
            s = obs[0, j]  # np.add.reduce over axis 0: row by row, in the rows' dtype
            for i in range(1, n):
                s += obs[i, j]
            batch_mean = obs.dtype.type(s / n)  # np.mean's true_divide into its dtype
            q = obs.dtype.type(0.0)  # 0 + x*x is x*x: the same sum as NumPy's from its first
            for i in range(n):
                x = obs[i, j] - batch_mean
                q += x * x
            batch_var = obs.dtype.type(q / n)
            # RunningMeanStd.update_from_moments, operation by operation
            delta = batch_mean - mean[j]
            new_mean = mean[j] + delta * n / total
            # batch_var * n: float32 times NumPy's weak Python int is a float32 product
            m_2 = (var[j] * count + batch_var * obs.dtype.type(n)
                   + delta * delta * count * n / (count + n))
            mean[j] = new_mean
            var[j] = m_2 / (count + n)
    for j in range(d):
        scale = np.sqrt(var[j] + epsilon)
        for i in range(n):
            x = (obs[i, j] - mean[j]) / scale
            if x < -clip:  # np.clip; NaN passes through
                x = -clip
            elif x > clip:
                x = clip
            out[i, j] = x


def normalize_observations(rms: RunningMeanStd, obs: np.ndarray, update: bool, epsilon: float,
                           clip: float) -> np.ndarray:
    """SB3's ``obs_rms.update(obs)`` (if ``update``) then ``normalize_obs(obs)`` as float32,
    for a batch of flat observations (n, d); ``rms`` is updated in place."""
    if rms.mean.dtype != np.float64 or rms.var.dtype != np.float64 or rms.mean.ndim != 1:
        rms.mean = np.array(rms.mean, dtype=np.float64).reshape(-1)
        rms.var = np.array(rms.var, dtype=np.float64).reshape(-1)
    out = np.empty(obs.shape, np.float32)
    _normalize_kernel(obs, rms.mean, rms.var, float(rms.count), update, float(epsilon),
                      float(clip), out)
    if update:
        rms.count = obs.shape[0] + rms.count
    return out


PAIRWISE_MAX = 128  # more values than this: NumPy splits the sum (SB3's own code serves them)


@njit(cache=True)
def _pairwise_sum(a, n):  # pragma: no cover - numba
    """NumPy's sum of a contiguous float array of up to 128 values (``pairwise_sum`` in
    numpy/_core/src/umath/loops_utils.h.src): under 8 in turn; else in eight interleaved
    sums joined as a tree, then the rest in turn."""
    if n < 8:
        s = a.dtype.type(0.0)
        for i in range(n):
            s += a[i]
        return s
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        s += a[i]
        i += 1
    return s


@njit(cache=True)
def _reward_kernel(returns, rewards, dones, gamma, moments, update, scale, epsilon, clip, out
                   ):  # pragma: no cover - numba
    n = returns.shape[0]
    if update:  # VecNormalize._update_reward: RunningMeanStd.update (np.mean, np.var, 1-D)
        for i in range(n):
            returns[i] = returns[i] * gamma + rewards[i]
        batch_mean = _pairwise_sum(returns, n) / n
        deviation = np.empty(n)
        for i in range(n):
            x = returns[i] - batch_mean
            deviation[i] = x * x
        batch_var = _pairwise_sum(deviation, n) / n
        mean, var, count = moments[0], moments[1], moments[2]
        delta = batch_mean - mean
        moments[0] = mean + delta * n / (count + n)
        m_2 = var * count + batch_var * n + delta * delta * count * n / (count + n)
        moments[1] = m_2 / (count + n)
        moments[2] = n + count
    root = np.sqrt(moments[1] + epsilon)
    for i in range(n):  # normalize_reward
        x = rewards[i] / root if scale else np.float64(rewards[i])
        if scale:
            if x < -clip:
                x = -clip
            elif x > clip:
                x = clip
        out[i] = x
        if dones[i]:
            returns[i] = 0.0


def normalize_rewards(normalize: VecNormalize, rewards: np.ndarray, dones: np.ndarray
                      ) -> np.ndarray:
    """SB3's ``_update_reward(rewards)`` (if training), ``normalize_reward(rewards)`` and
    ``returns[dones] = 0`` of ``normalize``, in place, for a 1-D float array of returns."""
    rms = normalize.ret_rms
    moments = np.array([rms.mean, rms.var, rms.count], dtype=np.float64)
    out = np.empty(rewards.shape, np.float32)
    _reward_kernel(normalize.returns, rewards, dones, float(normalize.gamma), moments,
                   normalize.training, normalize.norm_reward, float(normalize.epsilon),
                   float(normalize.clip_reward), out)
    if normalize.training:
        rms.mean, rms.var, rms.count = moments[0], moments[1], float(moments[2])
    return out


class LeanVecNormalize(VecNormalize):
    """:class:`~stable_baselines3.common.vec_env.VecNormalize` with a cheaper ``step_wait``
    (module docstring) for flat float Box observations; any other space takes SB3's own."""

    def step_wait(self):
        if self.norm_obs and not (isinstance(self.obs_rms, RunningMeanStd)
                                  and len(self.observation_space.shape) == 1
                                  and np.dtype(self.observation_space.dtype).kind == "f"):
            return super().step_wait()
        obs, rewards, dones, infos = self.venv.step_wait()
        self.old_obs = obs
        self.old_reward = rewards
        if self.norm_obs:
            normalized = normalize_observations(self.obs_rms, obs, self.training, self.epsilon,
                                                self.clip_obs)
        else:
            normalized = obs.copy()
        if (self.returns.dtype == np.float64 and self.returns.ndim == 1
                and self.returns.flags.c_contiguous and len(self.returns) <= PAIRWISE_MAX):
            rewards = normalize_rewards(self, rewards, dones)
        else:
            if self.training:
                self._update_reward(rewards)
            rewards = self.normalize_reward(rewards)
            self.returns[dones] = 0
        if dones.any():
            for idx in np.flatnonzero(dones):
                if "terminal_observation" in infos[idx]:
                    infos[idx]["terminal_observation"] = self.normalize_obs(
                        infos[idx]["terminal_observation"])
        return normalized, rewards, dones, infos

    def save(self, save_path) -> None:
        """Pickle as a plain VecNormalize (readable without avmc)."""
        plain = VecNormalize.__new__(VecNormalize)
        plain.__dict__.update(self.__dict__)  # its __getstate__ drops the venv
        with open(save_path, "wb") as f:
            pickle.dump(plain, f)

    @classmethod
    def load(cls, load_path, venv: VecEnv) -> LeanVecNormalize:
        """Any VecNormalize file, as a LeanVecNormalize around ``venv`` (read without running
        code from it: :func:`~avmc.rl.unpickling.read_vec_normalize`)."""
        normalize = read_vec_normalize(load_path)
        normalize.set_venv(venv)
        return cls.of(normalize)

    @classmethod
    def of(cls, normalize: VecNormalize) -> LeanVecNormalize:
        """``normalize``'s statistics and settings (shared, not copied) in a LeanVecNormalize."""
        lean = cls.__new__(cls)
        lean.__dict__.update(normalize.__dict__)
        lean.class_attributes = dict(inspect.getmembers(cls))
        return lean
