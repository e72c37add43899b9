"""Policy contract and loading: a policy maps observations to a diagonal Gaussian over the action vector.

Contract (what SND needs, paper Sec. "Distance for Stochastic Policies"): ``mean, std = policy(obs)`` with
``obs`` float [B, obs_dim] and ``mean``, ``std`` float64 numpy [B, A] (action units, std >= 0, one batched
forward pass under ``torch.no_grad``).

Two file formats are accepted; neither executes Python code from the file:

(a) TorchScript (``torch.jit.save`` of a scripted/traced module) whose ``forward(obs[B, obs_dim])``
    returns the tuple ``(mean[B, A], std[B, A])``. Optional integer attributes ``obs_dim`` / ``action_dim``
    on the module declare the dimensions; otherwise they are found by a probe forward on zeros.
(b) A plain MLP checkpoint: a dict of tensors saved with ``torch.save(state_dict)`` and loaded with
    ``torch.load(weights_only=True)``, plus an architecture file (YAML via ``yaml.safe_load`` or JSON), by
    default next to the checkpoint: ``<path>.yaml``, ``<path>.yml``, ``<path>.json`` or the same names with
    the checkpoint's suffix replaced. Architecture keys (only ``type`` is required)::

        type: mlp                # the only architecture
        obs_dim: 7               # optional, checked against the weights
        action_dim: 2            # optional, checked against the weights
        hidden: [64, 64]         # optional, checked against the weights
        activation: tanh         # tanh|relu|elu|leaky_relu|gelu|silu|sigmoid|softplus|identity
        prefix: ""               # key prefix of the Linear layers ("<prefix><i>.weight" / ".bias")
        state_dict_key: null     # take checkpoint[state_dict_key] first (e.g. "state_dict")
        agent_index: null        # stacked per-agent weights [n_agents, out, in]: take this agent's slice
        std: output              # output: last layer gives 2A = [loc, scale param]; parameter: a tensor
        std_key: log_std         # with std: parameter, the checkpoint key of the A-vector
        scale_mapping: biased_softplus_1.0   # std = f(param): exp|softplus|biased_softplus_<b>|relu|abs|none
        scale_lb: 1.0e-4         # floor applied after the mapping (TorchRL NormalParamExtractor default)

    Linear layers are the ``<prefix><index>.weight`` / ``.bias`` pairs in increasing index order (the layout
    of ``torch.nn.Sequential`` and TorchRL's ``MLP``); the activation follows every layer but the last.
"""

from __future__ import annotations

import json
import math
import re
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Policy", "load_policy", "bad_rows", "ACTIVATIONS", "SCALE_MAPPINGS"]

ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu", "gelu", "silu", "sigmoid", "softplus", "identity")
SCALE_MAPPINGS = ("exp", "softplus", "biased_softplus_<bias>", "relu", "abs", "none")
_ARCH_KEYS = {"type", "obs_dim", "action_dim", "hidden", "activation", "prefix", "state_dict_key",
              "agent_index", "std", "std_key", "scale_mapping", "scale_lb"}


class Policy:
    """A loaded policy: ``mean, std = policy(obs[B, obs_dim])`` -> float64 numpy [B, A] each.

    ``obs_dim`` / ``action_dim`` are ints when declared (architecture file, TorchScript attributes) or found
    by :meth:`check_obs_dim`'s probe; None while unknown. ``name`` is the file name (used in messages).
    """

    def __init__(self, module: Any, name: str, obs_dim: int | None = None, action_dim: int | None = None,
                 source: str = "torchscript"):
        import torch

        self._torch = torch
        self.module = module
        self.name = name
        self.source = source
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        params = list(module.parameters()) if hasattr(module, "parameters") else []
        self.dtype = params[0].dtype if params and params[0].is_floating_point() else torch.float32

    def __repr__(self) -> str:
        return f"Policy({self.name!r}, {self.source}, obs_dim={self.obs_dim}, action_dim={self.action_dim})"

    def forward(self, obs: np.ndarray, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """One forward pass on [B, obs_dim] -> float64 (mean, std) [B, A]; bad shapes/values: ValueError.

        ``check=False`` skips the per-row value checks (finite, std >= 0) so a caller can drop bad rows itself
        (see :func:`bad_rows`); shapes are always checked.
        """
        torch = self._torch
        arr = np.asarray(obs)
        if arr.ndim != 2:
            raise ValueError(f"policy {self.name}: observations must be [batch, obs_dim], got {arr.shape}")
        if self.obs_dim is not None and arr.shape[1] != self.obs_dim:
            raise ValueError(f"policy {self.name} expects obs_dim {self.obs_dim}, observations have "
                             f"{arr.shape[1]}")
        x = torch.from_numpy(np.ascontiguousarray(arr)).to(self.dtype)
        with torch.no_grad():
            try:
                out = self.module(x)
            except Exception as err:  # TorchScript raises torch.jit.Error / RuntimeError on bad shapes
                raise ValueError(f"policy {self.name}: forward on observations of shape {tuple(arr.shape)} "
                                 f"failed: {str(err).strip().splitlines()[-1] if str(err).strip() else err!r}"
                                 ) from err
        if not (isinstance(out, (tuple, list)) and len(out) == 2):
            raise ValueError(f"policy {self.name}: forward must return (mean, std), got {type(out).__name__}")
        mean, std = (np.asarray(t.detach().to(torch.float64).cpu().numpy()) if hasattr(t, "detach")
                     else np.asarray(t, dtype=np.float64) for t in out)
        batch = arr.shape[0]
        if mean.ndim != 2 or mean.shape[0] != batch or std.shape != mean.shape:
            raise ValueError(f"policy {self.name}: forward returned mean {mean.shape} and std {std.shape}; "
                             f"expected both [{batch}, action_dim]")
        if self.action_dim is not None and mean.shape[1] != self.action_dim:
            raise ValueError(f"policy {self.name} declares action_dim {self.action_dim} but returned "
                             f"{mean.shape[1]} action dimensions")
        if not check:
            return mean, std
        if not (np.isfinite(mean).all() and np.isfinite(std).all()):
            rows = sorted({int(r) for r in np.argwhere(~(np.isfinite(mean) & np.isfinite(std)))[:, 0]})
            raise ValueError(f"policy {self.name}: non-finite mean/std for batch rows {rows[:10]}")
        if (std < 0).any():
            rows = sorted({int(r) for r in np.argwhere(std < 0)[:, 0]})
            raise ValueError(f"policy {self.name}: negative std for batch rows {rows[:10]}")
        return mean, std

    __call__ = forward

    def check_obs_dim(self, obs_dim: int) -> None:
        """Raise a clear ValueError if this policy cannot take observations of ``obs_dim`` values.

        With a declared obs_dim this is a comparison; otherwise a probe forward on zeros [1, obs_dim] is run,
        and on success obs_dim (and action_dim) are recorded.
        """
        obs_dim = int(obs_dim)
        if self.obs_dim is not None:
            if self.obs_dim != obs_dim:
                raise ValueError(f"policy {self.name} expects obs_dim {self.obs_dim}, observations have "
                                 f"{obs_dim}")
            return
        try:
            mean, _ = self.forward(np.zeros((1, obs_dim), dtype=np.float32))
        except ValueError as err:
            raise ValueError(f"policy {self.name} does not accept observations with obs_dim {obs_dim} "
                             f"(probe forward on zeros failed: {err})") from err
        self.obs_dim = obs_dim
        self.action_dim = int(mean.shape[1])


def bad_rows(mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Boolean [B]: rows with a non-finite mean/std or a negative std (not a valid Gaussian)."""
    return ~(np.isfinite(mean).all(axis=1) & np.isfinite(std).all(axis=1)) | (std < 0).any(axis=1)


# ----------------------------------------------------------------------------------------------------------
# loading
# ----------------------------------------------------------------------------------------------------------


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else repr(err)


def _is_torchscript(path: Path) -> bool:
    """TorchScript archives are zips with a ``<root>/code/`` directory; torch.save checkpoints have none."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any(re.match(r"^[^/]+/code/", name) for name in archive.namelist())


def _default_arch(path: Path) -> Path | None:
    candidates = [Path(f"{path}{ext}") for ext in (".yaml", ".yml", ".json")]
    candidates += [path.with_suffix(ext) for ext in (".yaml", ".yml", ".json")]
    for cand in candidates:
        if cand.is_file() and cand != path:
            return cand
    return None


def _read_arch(arch: str | Path | Mapping) -> dict:
    if isinstance(arch, Mapping):
        return dict(arch)
    arch_path = Path(arch)
    if not arch_path.is_file():
        raise ValueError(f"architecture file {arch_path} not found")
    text = arch_path.read_text()
    try:
        if arch_path.suffix == ".json":
            spec = json.loads(text)
        else:
            import yaml

            spec = yaml.safe_load(text)
    except Exception as err:
        raise ValueError(f"architecture file {arch_path} does not parse: {err}") from err
    if not isinstance(spec, dict):
        raise ValueError(f"architecture file {arch_path} must hold a mapping, got {type(spec).__name__}")
    return spec


def _activation(name: str):
    import torch

    table = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "elu": torch.nn.ELU,
             "leaky_relu": torch.nn.LeakyReLU, "gelu": torch.nn.GELU, "silu": torch.nn.SiLU,
             "sigmoid": torch.nn.Sigmoid, "softplus": torch.nn.Softplus, "identity": torch.nn.Identity}
    if name not in table:
        raise ValueError(f"unknown activation {name!r}; expected one of {', '.join(ACTIVATIONS)}")
    return table[name]()


def _scale_fn(name: str):
    """std = f(raw) for the scale mappings of TorchRL/BenchMARL (``biased_softplus_<b>``: softplus(x + c) with
    softplus(c) = b, so f(0) = b)."""
    import torch

    if name in ("exp",):
        return torch.exp
    if name == "softplus":
        return torch.nn.functional.softplus
    if name == "relu":
        return torch.relu
    if name == "abs":
        return torch.abs
    if name in ("none", "identity"):
        return lambda x: x
    m = re.fullmatch(r"biased_softplus_([0-9.eE+-]+)", name)
    if m:
        bias = float(m.group(1))
        if not bias > 0:
            raise ValueError(f"scale_mapping {name!r}: the bias must be > 0")
        shift = math.log(math.expm1(bias))  # inverse softplus
        return lambda x: torch.nn.functional.softplus(x + shift)
    raise ValueError(f"unknown scale_mapping {name!r}; expected one of {', '.join(SCALE_MAPPINGS)}")


def _build_mlp(state: Mapping[str, Any], spec: dict, name: str):
    import torch

    unknown = set(spec) - _ARCH_KEYS
    if unknown:
        raise ValueError(f"architecture for {name}: unknown keys {sorted(unknown)}; "
                         f"known: {sorted(_ARCH_KEYS)}")
    if spec.get("type") != "mlp":
        raise ValueError(f"architecture for {name}: type must be 'mlp', got {spec.get('type')!r}")
    key = spec.get("state_dict_key")
    if key is not None:
        if key not in state:
            raise ValueError(f"checkpoint {name} has no key {key!r} (state_dict_key); "
                             f"keys: {sorted(state)[:10]}")
        state = state[key]
    if not isinstance(state, Mapping):
        raise ValueError(f"checkpoint {name} is not a dict of tensors (got {type(state).__name__})")
    prefix = str(spec.get("prefix", "") or "")
    agent_index = spec.get("agent_index")
    pattern = re.compile(rf"^{re.escape(prefix)}(\d+)\.weight$")
    indices: list = sorted(int(m.group(1)) for k in state if (m := pattern.match(str(k))))
    if not indices and f"{prefix}weight" in state:  # a single torch.nn.Linear
        indices = [""]
    if not indices:
        raise ValueError(f"checkpoint {name}: no Linear layers '{prefix}<i>.weight' found; "
                         f"keys: {sorted(map(str, state))[:10]}")

    def tensor(k: str):
        t = state.get(k)
        if t is None or not isinstance(t, torch.Tensor):
            raise ValueError(f"checkpoint {name}: missing tensor {k!r}")
        if agent_index is not None:
            if t.dim() < 2 or not 0 <= int(agent_index) < t.shape[0]:
                raise ValueError(f"checkpoint {name}: tensor {k!r} of shape {tuple(t.shape)} has no agent "
                                 f"{agent_index} on its leading (agent) axis")
            t = t[int(agent_index)]
        return t.detach().to(torch.float32)

    layers = []
    sizes = []
    for n_layer, idx in enumerate(indices):
        stem = f"{prefix}{idx}." if idx != "" else prefix
        w = tensor(f"{stem}weight")
        b = tensor(f"{stem}bias")
        if w.dim() != 2 or b.shape != (w.shape[0],):
            raise ValueError(f"checkpoint {name}: layer {idx} has weight {tuple(w.shape)} and bias "
                             f"{tuple(b.shape)}; expected [out, in] and [out]")
        if sizes and w.shape[1] != sizes[-1]:
            raise ValueError(f"checkpoint {name}: layer {idx} takes {w.shape[1]} inputs but the previous "
                             f"layer gives {sizes[-1]}")
        if not sizes:
            sizes.append(int(w.shape[1]))
        sizes.append(int(w.shape[0]))
        lin = torch.nn.Linear(w.shape[1], w.shape[0])
        with torch.no_grad():
            lin.weight.copy_(w)
            lin.bias.copy_(b)
        layers.append(lin)
        if n_layer < len(indices) - 1:
            layers.append(_activation(str(spec.get("activation", "tanh"))))
    body = torch.nn.Sequential(*layers).eval()

    std_mode = spec.get("std", "output")
    mapping = _scale_fn(str(spec.get("scale_mapping", "biased_softplus_1.0")))
    scale_lb = float(spec.get("scale_lb", 1e-4))
    if not (math.isfinite(scale_lb) and scale_lb >= 0):
        raise ValueError(f"architecture for {name}: scale_lb must be finite and >= 0, got {scale_lb!r}")
    out = sizes[-1]
    if std_mode == "output":
        if out % 2:
            raise ValueError(f"checkpoint {name}: last layer has {out} outputs; with std: output it must be "
                             "2 * action_dim ([loc, scale])")
        action_dim = out // 2
        std_param = None
    elif std_mode == "parameter":
        action_dim = out
        std_key = spec.get("std_key", "log_std")
        std_param = tensor(str(std_key)).reshape(-1)
        if std_param.shape[0] != action_dim:
            raise ValueError(f"checkpoint {name}: {std_key!r} has {std_param.shape[0]} values for "
                             f"{action_dim} action dimensions")
    else:
        raise ValueError(f"architecture for {name}: std must be 'output' or 'parameter', got {std_mode!r}")

    for field, actual in (("obs_dim", sizes[0]), ("action_dim", action_dim)):
        if spec.get(field) is not None and int(spec[field]) != actual:
            raise ValueError(f"architecture for {name} says {field} {spec[field]} but the weights give "
                             f"{actual}")
    if spec.get("hidden") is not None and [int(h) for h in spec["hidden"]] != sizes[1:-1]:
        raise ValueError(f"architecture for {name} says hidden {list(spec['hidden'])} but the weights give "
                         f"{sizes[1:-1]}")

    class _GaussianMlp(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.body = body
            if std_param is not None:
                self.register_buffer("std_raw", std_param.clone())

        def forward(self, x):
            y = self.body(x)
            if std_param is None:
                loc, raw = y[..., :action_dim], y[..., action_dim:]
            else:
                loc, raw = y, self.std_raw.expand_as(y)
            return loc, torch.clamp(mapping(raw), min=scale_lb)

    return _GaussianMlp().eval(), sizes[0], action_dim


def load_policy(path: str | Path, arch: str | Path | Mapping | None = None) -> Policy:
    """Load a policy file (TorchScript ``.pt`` or a weights-only MLP checkpoint + architecture).

    ``arch`` names the architecture file (or is the mapping itself); by default a ``.yaml``/``.yml``/``.json``
    next to ``path`` is used when ``path`` is not TorchScript. Raises ValueError with a clear message for a
    missing file, a file that is neither format, a checkpoint that holds anything but tensors (weights_only
    refuses to unpickle code) or an architecture that does not match the weights.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy file {path} not found")
    name = path.name
    if arch is None and _is_torchscript(path):
        try:
            with warnings.catch_warnings():  # torch >= 2.9 marks torch.jit deprecated; it is still supported
                warnings.simplefilter("ignore", DeprecationWarning)
                module = torch.jit.load(str(path), map_location="cpu")
        except Exception as err:
            raise ValueError(f"policy {name}: not a loadable TorchScript archive: {err}") from err
        module.eval()
        dims = {}
        for field in ("obs_dim", "action_dim"):
            value = getattr(module, field, None)
            if isinstance(value, int) and not isinstance(value, bool) and value > 0:
                dims[field] = value
        return Policy(module, name, dims.get("obs_dim"), dims.get("action_dim"), source="torchscript")
    if arch is None:
        arch = _default_arch(path)
        if arch is None:
            raise ValueError(f"policy {name} is not TorchScript and no architecture file was given or found "
                             f"next to it ({path}.yaml/.json or {path.with_suffix('.yaml').name}/.json)")
    spec = _read_arch(arch)
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"policy {name}: cannot load as a weights-only checkpoint "
                         f"(torch.load(weights_only=True)): {_first_line(err)}") from err
    module, obs_dim, action_dim = _build_mlp(state, spec, name)
    return Policy(module, name, obs_dim, action_dim, source="mlp_checkpoint")
