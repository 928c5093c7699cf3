#!/usr/bin/env python3
"""A `rally soak` under injected faults (issue 24): seeded random kill -9 of the policy
process and of the hot standby (each restarted at once with its own command line, as a
supervisor would), bad live parameter swaps, and the resident memory of every process
sampled over the run. It then checks what the issue asks of such a run and prints one
line per check and a JSON summary:

- the soak completes (exit 0) within its duration plus a minute, no process hangs;
- every bad swap is refused (`rally publish` exit 2, "rejected");
- the report lists every injected fault: a `policy_lost` per policy kill, a standby fault
  per standby kill;
- no shared memory of the instance is left in /dev/shm;
- every process's memory is flat (the last tenth of its samples within 10% of the first
  tenth's median, at most 1 MiB more).

    python3 benches/soak_faults.py --duration 3600 --kills 20 --bad-swaps 10 \
        --json docs/measurements/soak-faults.json

Standard library only; Linux (/proc). Run after `cargo build --release --workspace`.
"""

import argparse
import json
import os
import pathlib
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]


def children(pid):
    """(pid, argv) of the processes whose parent is `pid`."""
    found = []
    for entry in pathlib.Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            parent = int(stat.rsplit(")", 1)[1].split()[1])
            if parent == pid:
                argv = (entry / "cmdline").read_bytes().split(b"\0")
                found.append((int(entry.name), [a.decode() for a in argv if a]))
        except (OSError, ValueError, IndexError):
            continue
    return found


def role(argv):
    text = " ".join(argv)
    if "sim-process" in text:
        return "simulator"
    if "policy-process" in text:
        return "standby" if "--standby" in argv else "policy"
    return None


def rss_kib(pid):
    try:
        for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def bad_blobs(folder, good):
    """Blobs a policy must refuse: corrupt, truncated, NaN weights, empty, huge values."""
    data = good.read_bytes()
    header_len = int.from_bytes(data[:8], "little")
    body = bytearray(data)
    nan = bytearray(data)
    nan[8 + header_len:8 + header_len + 4] = b"\x00\x00\xc0\x7f"
    blobs = {
        "corrupt": b"\x05\x00\x00\x00\x00\x00\x00\x00{not json",
        "truncated": bytes(body[: len(body) // 2]),
        "nan": bytes(nan),
        "empty": b"",
        "text": b"not a policy at all",
    }
    paths = []
    for name, content in blobs.items():
        path = folder / f"{name}.safetensors"
        path.write_bytes(content)
        paths.append((name, path))
    return paths


def shm_entries(instance):
    return sorted(p.name for p in pathlib.Path("/dev/shm").iterdir() if instance in p.name)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=3600.0, help="soak seconds")
    parser.add_argument("--kills", type=int, default=20, help="kill -9 of policy or standby")
    parser.add_argument("--bad-swaps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=20261222)
    parser.add_argument("--sample-every-s", type=float, default=10.0)
    parser.add_argument("--no-fifo", action="store_true", help="pass --no-fifo to rally soak")
    parser.add_argument("--json", type=pathlib.Path, help="write the summary here")
    args = parser.parse_args()
    if args.duration < 30 or args.kills < 0 or args.bad_swaps < 0:
        sys.exit("soak_faults: --duration must be at least 30 s, counts at least 0")

    rng = random.Random(args.seed)
    bin_dir = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release"
    rally = bin_dir / "rally"
    if not rally.exists():
        sys.exit(f"soak_faults: {rally} not built (cargo build --release --workspace)")
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="rally-soak-faults-"))
    instance = f"soakfaults-{os.getpid()}"
    report_path = scratch / "report.json"
    command = [str(rally), "soak", "--duration", f"{args.duration}s", "--report",
               str(report_path), "--instance", instance]
    if args.no_fifo:
        command.append("--no-fifo")
    started = time.monotonic()
    launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)

    # The faults' times: spread over the middle of the run, seeded.
    span = (0.1 * args.duration, 0.85 * args.duration)
    kills = sorted((rng.uniform(*span), rng.choice(["policy", "standby"]))
                   for _ in range(args.kills))
    swaps = sorted(rng.uniform(*span) for _ in range(args.bad_swaps))
    blobs = bad_blobs(scratch, REPO / "policies" / "default.safetensors")
    events = sorted([(t, "kill", who) for t, who in kills] + [(t, "swap", i)
                    for i, t in enumerate(swaps)])

    restarted = []  # processes this script started again
    memory = {}  # (role, pid) -> [kib]
    done_kills = {"policy": 0, "standby": 0}
    swap_results = []
    next_sample = 0.0
    while launcher.poll() is None:
        now = time.monotonic() - started
        if now >= next_sample:
            processes = [(launcher.pid, ["rally"])] + children(launcher.pid) + \
                [(p.pid, argv) for p, argv in restarted if p.poll() is None]
            for pid, argv in processes:
                name = "launcher" if argv == ["rally"] else role(argv)
                kib = rss_kib(pid)
                if name and kib is not None:
                    memory.setdefault(f"{name}:{pid}", []).append(kib)
            next_sample = now + args.sample_every_s
        if events and now >= events[0][0]:
            _, kind, what = events.pop(0)
            if kind == "kill":
                targets = [(pid, argv) for pid, argv in children(launcher.pid)
                           + [(p.pid, argv) for p, argv in restarted if p.poll() is None]
                           if role(argv) == what]
                if targets:
                    pid, argv = targets[0]
                    os.kill(pid, signal.SIGKILL)
                    done_kills[what] += 1
                    time.sleep(1.0)
                    restarted.append((subprocess.Popen(argv, stdout=subprocess.DEVNULL,
                                                       stderr=subprocess.DEVNULL), argv))
            else:
                name, path = blobs[what % len(blobs)]
                result = subprocess.run([str(rally), "publish", "--instance", instance,
                                         "--params", str(path)], capture_output=True, text=True)
                swap_results.append({"blob": name, "exit": result.returncode,
                                     "line": result.stderr.strip()})
        time.sleep(0.2)
        if time.monotonic() - started > args.duration + 60:
            launcher.kill()
            break
    output = launcher.communicate()[0]
    wall = time.monotonic() - started
    # Restarted processes end with the simulator; give them a few seconds.
    deadline = time.monotonic() + 10
    hung = []
    for process, argv in restarted:
        try:
            process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            hung.append(" ".join(argv))
            process.kill()

    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    faults = report.get("faults", [])
    kinds = [f.get("kind", "") if isinstance(f, dict) else str(f) for f in faults]
    lost = sum(1 for k in kinds if k == "policy_lost")
    standby_faults = sum(1 for k in kinds if "standby" in k)

    def flat(series):
        if len(series) < 10:
            return True
        tenth = max(1, len(series) // 10)
        first, last = statistics.median(series[:tenth]), statistics.median(series[-tenth:])
        return last <= max(first * 1.1, first + 1024)

    checks = {
        "completed": launcher.returncode == 0 and wall <= args.duration + 60,
        "no process hung": not hung,
        "every bad swap refused": all(s["exit"] == 2 and "rejected" in s["line"]
                                      for s in swap_results)
                                  and len(swap_results) == args.bad_swaps,
        "a policy_lost per policy kill": lost >= done_kills["policy"],
        "a standby fault per standby kill": standby_faults >= done_kills["standby"],
        "no shared memory left": not shm_entries(instance),
        "flat memory in every process": all(flat(s) for s in memory.values()),
    }
    summary = {
        "duration_s": args.duration, "wall_s": round(wall, 1), "seed": args.seed,
        "kills": done_kills, "bad_swaps": swap_results, "exit": launcher.returncode,
        "policy_lost_faults": lost, "standby_faults": standby_faults,
        "deadline_misses": report.get("deadline_misses"),
        "memory_kib": {k: {"first": v[0], "max": max(v), "last": v[-1], "samples": len(v)}
                       for k, v in memory.items()},
        "leftover_shm": shm_entries(instance), "hung": hung, "checks": checks,
        "launcher_tail": output.strip().splitlines()[-3:],
    }
    for name, ok in checks.items():
        print(f"{'ok  ' if ok else 'FAIL'} {name}")
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1) + "\n")
    sys.exit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
