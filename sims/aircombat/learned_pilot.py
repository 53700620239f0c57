"""A frozen learned pilot: an H-PPO actor trained by experiments.opponent, run in numpy behind the pilot interface.

Pool workers import numpy, jsbsim and this package only, never JAX, so the policy's weights are exported from
the flax params (tart_jax's `Agent` with `use_representation=False`, an MLP torso) into an `.npz`, and the
forward pass below recomputes the actor's heads: phi (Dense-ReLU over the 40 features, Dense-ReLU), pi_d's
logits (Dense-ReLU-Dense), pi_c's pre-tanh mean and log-std (Dense-ReLU-Dense, split in two). The critic is not
exported (a frozen pilot never learns).

The pilot flies the raw stick, as the ownship's policy does: its a_c in [0, 1]^4 goes through the env's own
`controls_from_action`, so the opponent and the agent have the same controls and the trainer needs no second
action space (the scripted pilots' autopilot would cap the learned one at the autopilot's laws). It reads the
observation from the opponent's side (`observation.observe` with the two aircraft swapped, which the env fills
into `PilotView.observation` for a pilot whose `observes` is True) and samples its own stochastic policy from a
generator seeded at every reset from the env's seeded generator: the same seed gives the same episode. Sampled,
not greedy, because experiments.aircombat measured that a greedy policy never fires (a launch is one step of an
engagement, which a per-step argmax does not pick).

Files: `<stem>.npz` (the layers' kernels and biases as `<layer>/kernel`, `<layer>/bias`, and the action box as
`action_low`, `action_high`) beside `<stem>.json`, its manifest (how it was trained, its measured strength, and
the npz's sha256, which `load_policy` checks).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from sims.aircombat import observation as obs_mod
from sims.aircombat.autopilot import controls_from_action

# the exported layers, in forward order (flax's names in the params tree, "/"-joined)
PHI = ("phi/Dense_0", "phi/Dense_1")
DISCRETE_HEAD = ("actor/discrete_head/Dense_0", "actor/discrete_head/Dense_1")
CONTINUOUS_HEAD = ("actor/continuous_head/Dense_0", "actor/continuous_head/Dense_1")
LAYERS = PHI + DISCRETE_HEAD + CONTINUOUS_HEAD
# tart_jax.distributions: masked logits and tanh_normal's log-std clip
MASKED_LOGIT = -1e9
MIN_LOG_STD, MAX_LOG_STD = -5.0, 2.0
PACKAGE_DIR = Path(__file__).resolve().parent


def resolve_path(path: str | Path) -> Path:
    """A policy file's path: absolute as given, relative to this package's directory otherwise (the shipped
    `learned_pursuer.npz` is named by its file name)."""
    path = Path(path)
    return path if path.is_absolute() else PACKAGE_DIR / path


def manifest_path(path: str | Path) -> Path:
    return resolve_path(path).with_suffix(".json")


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class NumpyPolicy:
    """The actor of an exported policy. `heads(obs, mask)` batches over leading axes; float32 throughout."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        missing = [
            f"{layer}/{part}" for layer in LAYERS for part in ("kernel", "bias") if f"{layer}/{part}" not in arrays
        ]
        missing += [name for name in ("action_low", "action_high") if name not in arrays]
        if missing:
            raise ValueError(f"a learned policy needs the arrays {missing}, which are not in the file")
        self.layers = {
            layer: (np.asarray(arrays[f"{layer}/kernel"], np.float32), np.asarray(arrays[f"{layer}/bias"], np.float32))
            for layer in LAYERS
        }
        low, high = (np.asarray(arrays[name], np.float32) for name in ("action_low", "action_high"))
        self.center, self.half_width = (low + high) / 2, (high - low) / 2
        state_dim = self.layers[PHI[-1]][0].shape[1]
        # each chain of layers must fit end to end: this also refuses a TART actor, whose pi_c reads more than z
        for chain, inputs, outputs in (
            (PHI, obs_mod.OBS_DIM, state_dim),
            (DISCRETE_HEAD, state_dim, None),
            (CONTINUOUS_HEAD, state_dim, 2 * low.size),
        ):
            width = inputs
            for layer in chain:
                kernel, bias = self.layers[layer]
                if kernel.ndim != 2 or kernel.shape[0] != width or bias.shape != (kernel.shape[1],):
                    raise ValueError(
                        f"learned policy layer {layer}: kernel {kernel.shape} and bias {bias.shape} do "
                        f"not take {width} inputs (an H-PPO actor with an MLP torso is needed)"
                    )
                width = kernel.shape[1]
            if outputs is not None and width != outputs:
                raise ValueError(f"learned policy layers {chain} give {width} outputs, {outputs} are needed")

    @property
    def num_parameters(self) -> int:
        return sum(kernel.size + bias.size for kernel, bias in self.layers.values())

    def _dense(self, layer: str, x: np.ndarray) -> np.ndarray:
        kernel, bias = self.layers[layer]
        return x @ kernel + bias

    def _mlp(self, layers: tuple[str, ...], x: np.ndarray, relu_last: bool) -> np.ndarray:
        for i, layer in enumerate(layers):
            x = self._dense(layer, x)
            if relu_last or i < len(layers) - 1:
                x = np.maximum(x, 0.0)
        return x

    def heads(self, obs: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(masked logits, pre-tanh mean, clipped log-std) of obs (..., 40) float32 and mask (..., 4) bool."""
        z = self._mlp(PHI, np.asarray(obs, np.float32), relu_last=True)
        logits = np.where(mask, self._mlp(DISCRETE_HEAD, z, relu_last=False), np.float32(MASKED_LOGIT))
        mean, log_std = np.split(self._mlp(CONTINUOUS_HEAD, z, relu_last=False), 2, axis=-1)
        return logits, mean, np.clip(log_std, MIN_LOG_STD, MAX_LOG_STD)

    def squash(self, pre_tanh: np.ndarray) -> np.ndarray:
        """a_c in the action box, as `TanhNormal.squash`."""
        return (self.center + self.half_width * np.tanh(pre_tanh)).astype(np.float32)

    def act(self, obs: np.ndarray, mask: np.ndarray, rng: np.random.Generator | None) -> tuple[int, np.ndarray]:
        """One decision for one observation (40,): sampled with `rng`, or argmax a_d and the mean a_c if None."""
        logits, mean, log_std = self.heads(obs, mask)
        if rng is None:
            return int(np.argmax(logits)), self.squash(mean)
        p = np.exp(logits.astype(np.float64) - logits.max())
        cumulative = np.cumsum(p / p.sum())
        option = min(int(np.searchsorted(cumulative, rng.random(), side="right")), len(p) - 1)
        while not mask[option]:  # rounding at the CDF's top can land on a masked option (p exactly 0)
            option -= 1
        noise = rng.standard_normal(mean.shape).astype(np.float32)
        return option, self.squash(mean + np.exp(log_std) * noise)


def load_policy(path: str | Path, check_manifest: bool = True) -> NumpyPolicy:
    """The policy in `path` (.npz; relative paths from this package's directory). With `check_manifest`, the
    manifest beside it must exist and record the file's sha256 and the env's observation catalog."""
    path = resolve_path(path)
    if path.suffix != ".npz" or not path.is_file():
        raise FileNotFoundError(f"no learned policy file {path} (an .npz written by experiments.opponent)")
    if check_manifest:
        check_agreement(path)
    with np.load(path) as data:
        return NumpyPolicy({name: data[name] for name in data.files})


def check_agreement(path: str | Path) -> dict:
    """The manifest of the policy at `path`, after checking it describes that file: its sha256, its arrays'
    names and shapes, and the observation features it was trained on. ValueError naming the mismatch."""
    path = resolve_path(path)
    manifest_file = manifest_path(path)
    if not manifest_file.is_file():
        raise FileNotFoundError(f"the learned policy {path} has no manifest {manifest_file}")
    manifest = json.loads(manifest_file.read_text())
    digest = file_sha256(path)
    if manifest.get("sha256") != digest:
        raise ValueError(f"{manifest_file} records sha256 {manifest.get('sha256')}, but {path} has {digest}")
    with np.load(path) as data:
        shapes = {name: list(data[name].shape) for name in data.files}
    if manifest.get("arrays") != shapes:
        raise ValueError(f"{manifest_file} lists the arrays {manifest.get('arrays')}, {path} holds {shapes}")
    features = [p.name for p in obs_mod.OBSERVATION]
    if manifest.get("observation") != features:
        raise ValueError(
            f"{path} was trained on the observation {manifest.get('observation')}, the env observes {features}"
        )
    return manifest


class LearnedPilot:
    """The pilot interface of `opponents.ScriptedPilot` (reset(rng), act(view) -> (option, FCS commands)) over a
    `NumpyPolicy`; `greedy` plays argmax a_d and the mean a_c instead of sampling."""

    observes = True  # the env fills PilotView.observation for this pilot

    def __init__(self, path: str | Path, greedy: bool = False, policy: NumpyPolicy | None = None):
        self.path = str(path)
        self.policy = load_policy(path) if policy is None else policy
        self.greedy = greedy
        self.rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = np.random.default_rng(int(rng.integers(2**63)))

    def act(self, view) -> tuple[int, np.ndarray]:
        if view.observation is None:
            raise ValueError("a LearnedPilot needs PilotView.observation (the env fills it when pilot.observes)")
        option, a_c = self.policy.act(view.observation, view.mask, None if self.greedy else self.rng)
        return option, controls_from_action(a_c)
