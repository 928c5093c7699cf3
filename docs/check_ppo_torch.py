#!/usr/bin/env python3
"""PPO gradient check: the loss and its gradient that Rally's trainer computes with candle
(trainer/lib/src/ppo/model.rs) against the same networks and loss written in plain PyTorch.

    python3 docs/check_ppo_torch.py CASE.json

CASE.json is written by the Rust test trainer/lib/tests/ppo_torch.rs: the channel counts
and gating of the policy and value networks, the flat parameter vector (policy in
rally_policy's state_dict order | 8 log-stds | value network), one minibatch (windows,
actions, old log-probs, old values, advantages, returns), the loss coefficients, and
candle's loss parts and gradient. PyTorch recomputes everything in float64 from the same
float32 numbers with nn.Conv1d (kernel 2, dilations 1, 2, 4) and prints the largest
difference; exit code 1 if any gradient entry differs by more than 1e-5 (relative to
max(1, |g|)) or the loss by more than 1e-5.
"""

import json
import math
import sys

import torch
from torch import nn

HISTORY = 8
OBS_LEN = 11
JOINTS = 8
DILATIONS = (1, 2, 4)


class GatedConv(nn.Module):
    """tanh(filter(x)) * sigmoid(gate(x)), or tanh(filter(x)) when ungated."""

    def __init__(self, cin, cout, dilation, gated):
        super().__init__()
        self.filter = nn.Conv1d(cin, cout, 2, dilation=dilation)
        self.gate = nn.Conv1d(cin, cout, 2, dilation=dilation) if gated else None

    def forward(self, x):
        y = torch.tanh(self.filter(x))
        return y if self.gate is None else y * torch.sigmoid(self.gate(x))


class Cnn(nn.Module):
    """The paper's gated dilated CNN over (batch, 11 channels, 8 steps)."""

    def __init__(self, channels, gated, head_out, head_tanh, always_head):
        super().__init__()
        cins = [OBS_LEN, channels[0], channels[1]]
        self.conv1 = GatedConv(cins[0], channels[0], DILATIONS[0], gated[0])
        self.conv2 = GatedConv(cins[1], channels[1], DILATIONS[1], gated[1])
        self.conv3 = GatedConv(cins[2], channels[2], DILATIONS[2], gated[2])
        need_head = always_head or channels[2] != JOINTS
        self.head = nn.Linear(channels[2], head_out) if need_head else None
        self.head_tanh = head_tanh

    def forward(self, x):
        y = self.conv3(self.conv2(self.conv1(x)))[:, :, -1]
        if self.head is None:
            return y
        y = self.head(y)
        return torch.tanh(y) if self.head_tanh else y


def load_flat(module, flat, offset):
    for p in module.parameters():
        n = p.numel()
        with torch.no_grad():
            p.copy_(flat[offset:offset + n].view_as(p))
        offset += n
    return offset


def main():
    case = json.load(open(sys.argv[1]))
    torch.set_default_dtype(torch.float64)
    flat = torch.tensor(case["params"], dtype=torch.float64)
    policy = Cnn(case["policy_channels"], case["gated"], JOINTS, True, False)
    value = Cnn(case["value_channels"], case["gated"], 1, False, True)
    offset = load_flat(policy, flat, 0)
    log_std = nn.Parameter(flat[offset:offset + JOINTS].clone())
    offset = load_flat(value, flat, offset + JOINTS)
    assert offset == len(flat), (offset, len(flat))

    n = len(case["returns"])
    # Rally's windows are (batch, step, channel); Conv1d wants (batch, channel, step).
    x = torch.tensor(case["windows"]).view(n, HISTORY, OBS_LEN).transpose(1, 2)
    actions = torch.tensor(case["actions"]).view(n, JOINTS)
    old_log_prob = torch.tensor(case["old_log_prob"])
    old_value = torch.tensor(case["old_value"])
    advantages = torch.tensor(case["advantages"])
    returns = torch.tensor(case["returns"])
    c = case["coefficients"]

    mean = policy(x)
    dist = torch.distributions.Normal(mean, log_std.exp())
    new_log_prob = dist.log_prob(actions).sum(1)
    ratio = (new_log_prob - old_log_prob).exp()
    pg = torch.max(-advantages * ratio,
                   -advantages * ratio.clamp(1 - c["clip"], 1 + c["clip"])).mean()
    v = value(x).squeeze(1)
    unclipped = (v - returns) ** 2
    if c["value_clip"] is not None:
        clipped = old_value + (v - old_value).clamp(-c["value_clip"], c["value_clip"])
        v_loss = 0.5 * torch.max(unclipped, (clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * unclipped.mean()
    entropy = dist.entropy().sum(1).mean()
    loss = pg + c["value_coef"] * v_loss - c["entropy_coef"] * entropy
    loss.backward()

    grads = []
    for p in policy.parameters():
        grads.append(p.grad.flatten())
    grads.append(log_std.grad)
    for p in value.parameters():
        grads.append(p.grad.flatten())
    torch_grad = torch.cat(grads)
    rust_grad = torch.tensor(case["gradient"])
    scale = torch.clamp(torch_grad.abs(), min=1.0)
    worst_grad = ((torch_grad - rust_grad).abs() / scale).max().item()
    worst_loss = abs(loss.item() - case["loss"]) / max(1.0, abs(loss.item()))
    print(f"{len(flat)} parameters, batch {n}: loss torch {loss.item():.9f} "
          f"candle {case['loss']:.9f}; largest gradient difference {worst_grad:.3g}, "
          f"|grad| up to {torch_grad.abs().max().item():.3g}")
    if not (worst_grad <= 1e-5 and worst_loss <= 1e-5) or math.isnan(worst_grad):
        print("FAIL: candle's PPO gradient differs from PyTorch's by more than 1e-5")
        sys.exit(1)
    print("ok")


if __name__ == "__main__":
    main()
