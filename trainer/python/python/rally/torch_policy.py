"""Policy blobs as PyTorch modules: the architectures of policy-process/README.md.

A blob's tensor names and shapes are these modules' ``state_dict``; ``load_policy`` reads
the blob through Rust (so a bad blob is refused with Rust's message) and ``save_policy``
writes one through Rust (so what is written is what every Rust loader accepts). The action
filter is applied after the network by the Rust policy and is not part of the module; its
cutoff is kept as the module's ``action_filter_hz`` and written back by ``save_policy``.
"""

import numpy as np
import torch
from torch import nn

from rally import _rally
from rally._rally import HISTORY_LEN, JOINT_COUNT, OBS_LEN, RallyError


class ObsNorm(nn.Module):
    """x' = (x - mean) / std, then clipped to [-clip, clip] when a clip is set."""

    def __init__(self, clip=None):
        super().__init__()
        self.register_buffer("mean", torch.zeros(OBS_LEN))
        self.register_buffer("std", torch.ones(OBS_LEN))
        self.clip = clip

    def forward(self, x):
        x = (x - self.mean) / self.std
        return x if self.clip is None else x.clamp(-self.clip, self.clip)


class GatedConv(nn.Module):
    """tanh(filter(x)) * sigmoid(gate(x)), or tanh(filter(x)) when ungated."""

    def __init__(self, cin, cout, dilation, gated):
        super().__init__()
        self.filter = nn.Conv1d(cin, cout, kernel_size=2, dilation=dilation)
        self.gate = nn.Conv1d(cin, cout, kernel_size=2, dilation=dilation) if gated else None

    def forward(self, x):
        y = torch.tanh(self.filter(x))
        return y if self.gate is None else y * torch.sigmoid(self.gate(x))


class RallyCnn(nn.Module):
    """The gated dilated CNN: input [batch, 8, 11] raw observations (oldest first), output
    [batch, 8] actions in [-1, 1]."""

    arch = "cnn"

    def __init__(self, channels=(8, 12, 8), gating=(True, True, False), clip=None,
                 action_filter_hz=None):
        super().__init__()
        self.channels = [int(c) for c in channels]
        self.gating = [bool(g) for g in gating]
        self.conv1 = GatedConv(OBS_LEN, self.channels[0], 1, self.gating[0])
        self.conv2 = GatedConv(self.channels[0], self.channels[1], 2, self.gating[1])
        self.conv3 = GatedConv(self.channels[1], self.channels[2], 4, self.gating[2])
        self.head = nn.Linear(self.channels[2], JOINT_COUNT) if self.channels[2] != JOINT_COUNT else None
        self.obs_norm = ObsNorm(clip)
        self.action_filter_hz = action_filter_hz

    def forward(self, window):
        x = self.obs_norm(window).transpose(1, 2)  # time is Conv1d's length axis
        x = self.conv3(self.conv2(self.conv1(x)))[:, :, 0]
        return x if self.head is None else torch.tanh(self.head(x))

    def blob_metadata(self):
        return {"arch": "cnn", "channels": ",".join(str(c) for c in self.channels),
                "gating": ",".join("1" if g else "0" for g in self.gating)}


class RallyMlp(nn.Module):
    """The MLP baseline: the flattened window (88 values, oldest first) through tanh layers."""

    arch = "mlp"

    def __init__(self, hidden=(50, 10), clip=None, action_filter_hz=None):
        super().__init__()
        self.hidden = [int(h) for h in hidden]
        sizes = [HISTORY_LEN * OBS_LEN, *self.hidden, JOINT_COUNT]
        for i, (cin, cout) in enumerate(zip(sizes, sizes[1:]), start=1):
            self.add_module(f"fc{i}", nn.Linear(cin, cout))
        self.layers = len(sizes) - 1
        self.obs_norm = ObsNorm(clip)
        self.action_filter_hz = action_filter_hz

    def forward(self, window):
        x = self.obs_norm(window).flatten(1)
        for i in range(1, self.layers + 1):
            x = torch.tanh(getattr(self, f"fc{i}")(x))
        return x

    def blob_metadata(self):
        return {"arch": "mlp", "channels": ",".join(str(h) for h in self.hidden)}


HIERARCHICAL_FORMAT = "rally-hierarchical"
SUB_NETWORKS = ("forehand", "backhand")


class RallyHierarchical(nn.Module):
    """The hierarchical baseline's blob: two sub-networks (``forehand``, ``backhand``, each a
    ``RallyCnn`` or ``RallyMlp``) and the rule's parameters (``rule``: ``threshold_x``,
    ``samples``, ``gravity``, ``drag_constant``, ``ball_radius``). The rule picks one
    sub-network per throw from the ball's predicted landing x, which needs the episode's
    history; it runs in Rust (``rally.evaluate``, ``policy-process serve``), so this module
    holds the weights and has no ``forward``."""

    def __init__(self, forehand, backhand, threshold_x=0.0, samples=8, gravity=9.81,
                 drag_constant=0.0, ball_radius=0.02):
        super().__init__()
        self.forehand = forehand
        self.backhand = backhand
        self.rule = dict(threshold_x=float(threshold_x), samples=int(samples),
                         gravity=float(gravity), drag_constant=float(drag_constant),
                         ball_radius=float(ball_radius))


def _network(metadata, tensors, path):
    """A ``RallyCnn`` or ``RallyMlp`` from one network's metadata and tensors."""
    clip = float(metadata["obs_clip"]) if "obs_clip" in metadata else None
    hz = float(metadata["action_filter_hz"]) if "action_filter_hz" in metadata else None
    channels = [int(c) for c in metadata["channels"].split(",")]
    if metadata["arch"] == "cnn":
        gating = [g == "1" for g in metadata["gating"].split(",")]
        module = RallyCnn(channels, gating, clip, hz)
    elif metadata["arch"] == "mlp":
        module = RallyMlp(channels, clip, hz)
    else:  # parse_blob refuses any other architecture first
        raise RallyError(f"{path}: unknown architecture {metadata['arch']!r}")
    state = {name: torch.from_numpy(np.asarray(values).reshape(shape).copy())
             for name, shape, values in tensors}
    module.load_state_dict(state, strict=True)
    module.metadata = metadata
    return module.eval()


def load_policy(path):
    """The blob at ``path`` as a ``RallyCnn`` or ``RallyMlp`` in eval mode, or, for a
    hierarchical blob, a ``RallyHierarchical`` holding both."""
    metadata, tensors = _rally.read_blob(str(path))
    if metadata.get("format") != HIERARCHICAL_FORMAT:
        return _network(metadata, tensors, path)
    networks = {}
    for side in SUB_NETWORKS:
        prefix = side + "."
        networks[side] = _network(
            {k[len(prefix):]: v for k, v in metadata.items() if k.startswith(prefix)},
            [(n[len(prefix):], shape, v) for n, shape, v in tensors if n.startswith(prefix)],
            path)
    rule = {k[len("rule."):]: v for k, v in metadata.items() if k.startswith("rule.")}
    module = RallyHierarchical(networks["forehand"], networks["backhand"],
                               threshold_x=float(rule["threshold_x"]), samples=int(rule["samples"]),
                               gravity=float(rule["gravity"]),
                               drag_constant=float(rule["drag_constant"]),
                               ball_radius=float(rule["ball_radius"]))
    module.metadata = metadata
    return module.eval()


def _network_blob(module, prefix=""):
    """One network's metadata and tensors as a blob holds them, names under ``prefix``."""
    if not hasattr(module, "blob_metadata"):
        raise RallyError(f"save_policy: expected a RallyCnn, RallyMlp or RallyHierarchical, "
                         f"got {type(module).__name__}")
    metadata = module.blob_metadata()
    clip = module.obs_norm.clip
    if clip is not None:
        metadata["obs_clip"] = repr(float(np.float32(clip)))
    if module.action_filter_hz is not None:
        metadata["action_filter_hz"] = repr(float(module.action_filter_hz))
    tensors = []
    for name, value in module.state_dict().items():
        array = value.detach().cpu().to(torch.float32).contiguous().numpy()
        tensors.append((prefix + name, list(array.shape), np.ascontiguousarray(array.reshape(-1))))
    return {prefix + k: v for k, v in metadata.items()}, tensors


def save_policy(module, path):
    """Writes ``module`` as a blob (checked by Rust's loader first); returns its content hash."""
    if isinstance(module, RallyHierarchical):
        metadata = {"format": HIERARCHICAL_FORMAT}
        metadata.update({f"rule.{k}": repr(v) for k, v in module.rule.items()})
        tensors = []
        for side in SUB_NETWORKS:
            sub_metadata, sub_tensors = _network_blob(getattr(module, side), side + ".")
            metadata.update(sub_metadata)
            tensors += sub_tensors
        return _rally.write_blob(str(path), metadata, tensors)
    metadata, tensors = _network_blob(module)
    return _rally.write_blob(str(path), metadata, tensors)


def run_episode(module, observations):
    """The module's actions for a sequence of observations (T x 11) fed in order, the window
    starting filled with the first one (as the Rust policy runs an episode); T x 8."""
    observations = np.asarray(observations, dtype=np.float32)
    windows = np.empty((len(observations), HISTORY_LEN, OBS_LEN), dtype=np.float32)
    window = np.repeat(observations[:1], HISTORY_LEN, axis=0)
    for t, observation in enumerate(observations):
        window = np.concatenate([window[1:], observation[None]], axis=0)
        windows[t] = window
    with torch.no_grad():
        return module(torch.from_numpy(windows)).numpy()
