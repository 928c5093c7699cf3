#!/usr/bin/env python3
"""Optional check: Rally policy blobs load into plain PyTorch modules and give
the same actions as `policy-process infer`.

Needs torch, safetensors and numpy (pip install torch safetensors numpy; scipy
too for the action-filter check) and a release build of policy-process
(cargo build --release -p policy-process).

    python3 docs/check_torch.py [--binary target/release/policy-process]

For each architecture it creates a blob with `policy-process new`, gives it a
non-trivial normalizer and clip from the PyTorch side (so a blob written by
PyTorch is read back by Rust too), runs a random episode through both, and
prints the largest absolute difference; with scipy it also filters the torch
actions with scipy.signal.butter/lfilter (started at lfilter_zi * first action)
and compares with `infer --action-filter-hz`. Exit code 1 if any difference
exceeds 1e-5.
The Rust test suite does not depend on this script.
"""

import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

try:  # optional: checks the action filter against scipy too
    from scipy import signal
except ImportError:
    signal = None

HISTORY = 8
OBS_LEN = 11
JOINTS = 8


class ObsNorm(nn.Module):
    """x' = (x - mean) / std, then clip to [-clip, clip] when a clip is set."""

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
    """Input [batch, 8, 11] raw observations, oldest first; output [batch, 8] actions."""

    def __init__(self, channels, gating, clip=None):
        super().__init__()
        self.conv1 = GatedConv(OBS_LEN, channels[0], 1, gating[0])
        self.conv2 = GatedConv(channels[0], channels[1], 2, gating[1])
        self.conv3 = GatedConv(channels[1], channels[2], 4, gating[2])
        self.head = nn.Linear(channels[2], JOINTS) if channels[2] != JOINTS else None
        self.obs_norm = ObsNorm(clip)

    def forward(self, window):
        x = self.obs_norm(window).transpose(1, 2)  # time is Conv1d's length axis
        x = self.conv3(self.conv2(self.conv1(x)))[:, :, 0]
        return x if self.head is None else torch.tanh(self.head(x))


class RallyMlp(nn.Module):
    """The flattened window (88 values, oldest observation first) through tanh layers."""

    def __init__(self, hidden, clip=None):
        super().__init__()
        sizes = [HISTORY * OBS_LEN, *hidden, JOINTS]
        for i, (cin, cout) in enumerate(zip(sizes, sizes[1:]), start=1):
            self.add_module(f"fc{i}", nn.Linear(cin, cout))
        self.layers = len(sizes) - 1
        self.obs_norm = ObsNorm(clip)

    def forward(self, window):
        x = self.obs_norm(window).flatten(1)
        for i in range(1, self.layers + 1):
            x = torch.tanh(getattr(self, f"fc{i}")(x))
        return x


def load_rally_policy(path):
    """A blob -> (module, metadata). Any missing or extra tensor fails load_state_dict."""
    with safe_open(path, framework="pt") as blob:
        metadata = blob.metadata()
    channels = [int(c) for c in metadata["channels"].split(",")]
    clip = float(metadata["obs_clip"]) if "obs_clip" in metadata else None
    if metadata["arch"] == "cnn":
        gating = [g == "1" for g in metadata["gating"].split(",")]
        module = RallyCnn(channels, gating, clip)
    else:
        module = RallyMlp(channels, clip)
    module.load_state_dict(load_file(path), strict=True)
    return module.eval(), metadata


def run_episode(module, episode):
    """Feeds observations in order; the history starts filled with the first one."""
    window = np.repeat(episode[:1], HISTORY, axis=0)
    actions = []
    with torch.no_grad():
        for observation in episode:
            window = np.concatenate([window[1:], observation[None]], axis=0)
            batch = torch.from_numpy(window[None].astype(np.float32))
            actions.append(module(batch)[0].numpy())
    return np.stack(actions)


def check(binary, workdir, name, new_args, rng):
    blob = os.path.join(workdir, f"{name}.safetensors")
    subprocess.run([binary, "new", *new_args, "--seed", "5", "--output", blob], check=True,
                   stdout=subprocess.DEVNULL)
    # Rewrite the blob from PyTorch with a real normalizer and a clip.
    tensors = load_file(blob)
    with safe_open(blob, framework="pt") as f:
        metadata = f.metadata()
    tensors["obs_norm.mean"] = torch.from_numpy(rng.uniform(-0.5, 0.5, OBS_LEN).astype(np.float32))
    tensors["obs_norm.std"] = torch.from_numpy(rng.uniform(0.3, 2.0, OBS_LEN).astype(np.float32))
    metadata["obs_clip"] = "3"
    save_file(tensors, blob, metadata=metadata)

    module, _ = load_rally_policy(blob)
    flat = torch.cat([p.detach().flatten() for p in module.parameters()])
    # Rally's flat layout is module.parameters() order: compare with `inspect`'s tensor list.
    report = subprocess.run([binary, "inspect", blob], check=True, capture_output=True, text=True)
    listed = [line.split()[0] for line in report.stdout.split("tensors:")[1].splitlines()
              if line.strip() and not line.strip().startswith("obs_norm.")]
    torch_order = [name for name, _ in module.named_parameters()]
    if listed != torch_order:
        sys.exit(f"{name}: flat layout {listed} differs from module.parameters() {torch_order}")
    episode = rng.uniform(-2.0, 2.0, (200, OBS_LEN)).astype(np.float32)
    csv_in = os.path.join(workdir, f"{name}.csv")
    np.savetxt(csv_in, episode, delimiter=",", fmt="%.9g",
               header="x,y,j1,j2,j3,j4,j5,j6,ball_x,ball_y,ball_z", comments="")
    result = subprocess.run([binary, "infer", "--params", blob, "--input", csv_in],
                            check=True, capture_output=True, text=True)
    rust = np.loadtxt(result.stdout.splitlines(), delimiter=",", skiprows=1, dtype=np.float64)
    torch_actions = run_episode(module, episode).astype(np.float64)
    worst = float(np.abs(rust - torch_actions).max())
    print(f"{name:<28} params {flat.numel():>6}  steps {len(episode)}  max |rust - torch| = {worst:.3e}")
    if signal is not None:
        # The action filter: scipy's Butterworth, started in steady state at the first action.
        for cutoff in (2.0, 5.0, 10.0):
            result = subprocess.run([binary, "infer", "--params", blob, "--input", csv_in,
                                     "--action-filter-hz", str(cutoff)],
                                    check=True, capture_output=True, text=True)
            rust_filtered = np.loadtxt(result.stdout.splitlines(), delimiter=",", skiprows=1)
            b, a = signal.butter(2, cutoff, fs=100)
            zi = signal.lfilter_zi(b, a)
            expected = np.stack([signal.lfilter(b, a, torch_actions[:, j], zi=zi * torch_actions[0, j])[0]
                                 for j in range(JOINTS)], axis=1)
            difference = float(np.abs(rust_filtered - expected).max())
            print(f"{'':<28} filter {cutoff:>4} Hz  max |rust - scipy(torch)| = {difference:.3e}")
            worst = max(worst, difference)
    return worst


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--binary", default="target/release/policy-process")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    cases = [
        ("cnn 8-12-8 gating 1,1,0", ["--arch", "cnn"]),
        ("cnn 16-32-16 gating 1,1,1", ["--arch", "cnn", "--channels", "16,32,16", "--gating", "1,1,1"]),
        ("cnn 32-64-32 gating 1,1,1", ["--arch", "cnn", "--channels", "32,64,32", "--gating", "1,1,1"]),
        ("cnn 5,7,8 gating 0,1,1", ["--arch", "cnn", "--channels", "5,7,8", "--gating", "0,1,1"]),
        ("mlp 50,10", ["--arch", "mlp"]),
    ]
    with tempfile.TemporaryDirectory() as workdir:
        worst = max(check(args.binary, workdir, name, new_args, rng) for name, new_args in cases)
    print(f"torch {torch.__version__}: worst difference {worst:.3e} (tolerance 1e-5)")
    sys.exit(0 if worst <= 1e-5 else 1)


if __name__ == "__main__":
    main()
