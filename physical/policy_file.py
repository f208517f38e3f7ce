"""Exported policy files: load a TorchScript policy and check it decides for a scenario.

The one home of reading a policy file, used by the DBS's onboard controller
(:class:`physical.dbs.OnboardController`, ``physical --onboard``) and by ``learning evaluate``.
torch is imported here only to load the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .observation import obs_dim

ActFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class PolicyFileError(ValueError):
    """A policy file that is not an exported TorchScript policy, or not one for the scenario."""


def _not_torchscript(path: Path, exc: RuntimeError) -> PolicyFileError:
    import zipfile

    try:
        names = zipfile.ZipFile(path).namelist() if zipfile.is_zipfile(path) else []
    except (OSError, zipfile.BadZipFile):
        names = []
    if any(n.endswith("/data.pkl") for n in names) and not any(n.endswith("/constants.pkl") for n in names):
        return PolicyFileError(f"{path}: a torch.save file (such as a training checkpoint), not a TorchScript "
                               "policy; training exports the policy as policy.pt")
    reason = str(exc).strip().splitlines()[0].split(". ")[0] if str(exc).strip() else type(exc).__name__
    return PolicyFileError(f"{path}: not a TorchScript policy file ({reason})")


def _input_size(mod) -> int | None:
    """The observation length the module's first weight matrix takes, if it has one."""
    for _, t in mod.named_parameters():
        if t.dim() == 2:
            return int(t.shape[1])
    return None


def _clusters_of(d: int) -> int | None:
    for c in range(1, 65):
        if obs_dim(c) == d:
            return c
    return None


def load_torchscript(path, n_clusters: int | None = None) -> ActFn:
    """``act(obs (N, D) float32, mask (N, C+1) bool) -> actions (N,) int64`` from an exported file.

    Raises FileNotFoundError if there is no such file and :class:`PolicyFileError` if it is not
    TorchScript; given ``n_clusters``, also if the policy does not decide for that many clusters
    (checked on one all-zero observation)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file")
    try:
        mod = torch.jit.load(str(path), map_location="cpu")
    except RuntimeError as exc:
        raise _not_torchscript(path, exc) from None
    mod.eval()
    if n_clusters is not None:
        _check_clusters(mod, path, n_clusters)

    @torch.no_grad()
    def act(obs, mask):
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        m = torch.as_tensor(np.asarray(mask, dtype=bool))
        single = o.ndim == 1
        if single:
            o, m = o[None], m[None]
        a = mod(o, m).numpy()
        return a[0] if single else a

    return act


def _check_clusters(mod, path: Path, n_clusters: int) -> None:
    want = obs_dim(n_clusters)
    got = _input_size(mod)
    if got is not None and got != want:
        c = _clusters_of(got)
        made = f"{c} clusters (observations of {got} values)" if c else f"observations of {got} values"
        raise PolicyFileError(f"{path}: a policy for {made}, but the scenario has {n_clusters} clusters "
                              f"({want} values)")
    try:
        with torch.no_grad():
            a = mod(torch.zeros(1, want), torch.ones(1, n_clusters + 1, dtype=torch.bool))
    except RuntimeError as exc:
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__  # the cause
        raise PolicyFileError(f"{path}: fails on an observation of {n_clusters} clusters ({last})") from None
    if not (isinstance(a, torch.Tensor) and a.shape == (1,) and not a.is_floating_point()
            and 0 <= int(a[0]) <= n_clusters):
        raise PolicyFileError(f"{path}: forward(obs, mask) must return one action in 0..{n_clusters} per row")


