#!/usr/bin/env python3
"""A `rally soak` under injected faults (issue 24): seeded random kill -9 of the policy
process and of the hot standby (each restarted at once with its own command line, as a
supervisor would) and bad live parameter swaps. It then checks what the issue asks of such
a run and prints one line per check and a JSON summary:

- the soak completes (exit 0) within its duration plus a minute, no process hangs;
- every bad swap is refused (`rally publish` exit 2, "rejected");
- the report lists every injected fault: for each kill of the policy a `policy_lost`, for
  each kill of the standby a `standby_lost`, at a tick between the cycles the report (kept
  current on disk, `--report-every-s`) gave when the kill was sent and 30 s after;
- no shared memory of the instance is left: no iceoryx2 service of the instance
  (/tmp/iceoryx2/services names it) and no /dev/shm segment of those services;
- every process's memory is flat, from the report's `memory` (which `rally` samples for
  every process of the instance, restarted ones too): for each process sampled over at
  least a tenth of the run, its last sample at most 10% or 1 MiB (whichever is more)
  above its first.

    python3 benches/soak_faults.py --duration 3600 --kills 20 --bad-swaps 10 \
        --wait event --json docs/measurements/soak-faults.json

Standard library only; Linux (/proc). Run after `cargo build --release --workspace`.
"""

import argparse
import json
import os
import pathlib
import random
import signal
import subprocess
import sys
import tempfile
import threading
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


def alive(pid):
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return False


def instance_services(instance):
    """The hashes of the iceoryx2 services of `instance` (their static configs name it)."""
    hashes = set()
    folder = pathlib.Path("/tmp/iceoryx2/services")
    if not folder.is_dir():
        return hashes
    for path in folder.iterdir():
        try:
            text = path.read_text(errors="replace")
        except OSError:
            continue
        if f'/{instance}/' in text:
            hashes.add(path.name.split("_", 1)[-1].split(".")[0])
    return hashes


def report_cycles(path):
    """The cycles of the report kept current on disk (0 before it is written)."""
    try:
        return json.loads(path.read_text()).get("cycles", 0)
    except (OSError, ValueError):
        return 0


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


def shm_entries(hashes):
    return sorted(p.name for p in pathlib.Path("/dev/shm").iterdir()
                  if any(h in p.name for h in hashes))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=3600.0, help="soak seconds")
    parser.add_argument("--kills", type=int, default=20, help="kill -9 of policy or standby")
    parser.add_argument("--bad-swaps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=20261222)
    parser.add_argument("--wait", choices=["spin", "event"], default="event",
                        help="the policy's --wait (event: it does not spin a core)")
    parser.add_argument("--bin-dir", type=pathlib.Path,
                        help="where rally and its processes are (default: the build's)")
    parser.add_argument("--no-fifo", action="store_true", help="pass --no-fifo to rally soak")
    parser.add_argument("--policy", type=pathlib.Path,
                        default=REPO / "policies" / "default.safetensors",
                        help="the policy, and the good blob the bad ones are made from")
    parser.add_argument("--json", type=pathlib.Path, help="write the summary here")
    args = parser.parse_args()
    if args.duration < 30 or args.kills < 0 or args.bad_swaps < 0:
        sys.exit("soak_faults: --duration must be at least 30 s, counts at least 0")

    rng = random.Random(args.seed)
    bin_dir = args.bin_dir or \
        pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release"
    rally = bin_dir / "rally"
    if not args.policy.is_file():
        sys.exit(f"soak_faults: the policy {args.policy} does not exist (pass --policy)")
    if not rally.exists():
        sys.exit(f"soak_faults: {rally} not built (cargo build --release --workspace)")
    scratch = pathlib.Path(tempfile.mkdtemp(prefix="rally-soak-faults-"))
    instance = f"soakfaults-{os.getpid()}"
    report_path = scratch / "report.json"
    command = [str(rally), "soak", "--duration", f"{args.duration}s", "--report",
               str(report_path), "--report-every-s", "5", "--instance", instance,
               "--seed", str(args.seed), "--wait", args.wait, "--policy", str(args.policy)]
    if args.no_fifo:
        command.append("--no-fifo")
    started = time.monotonic()
    launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)

    # The faults' times: spread over the middle of the run, seeded.
    span = (0.1 * args.duration, 0.85 * args.duration)
    # Half the kills for each (the odd one for the policy), in a seeded order.
    victims = ["policy", "standby"] * (args.kills // 2) + ["policy"] * (args.kills % 2)
    rng.shuffle(victims)
    kills = sorted((rng.uniform(*span), who) for who in victims)
    swaps = sorted(rng.uniform(*span) for _ in range(args.bad_swaps))
    blobs = bad_blobs(scratch, args.policy)
    events = sorted([(t, "kill", who) for t, who in kills] + [(t, "swap", i)
                    for i, t in enumerate(swaps)])

    restarted = []  # processes this script started again
    done_kills = {"policy": 0, "standby": 0}
    kill_log = []  # {"who", "at_s", "report_cycles"}
    swap_results = []
    services = set()
    next_scan = 0.0
    output_lines = []
    reader = threading.Thread(target=lambda: output_lines.extend(launcher.stdout), daemon=True)
    reader.start()
    while launcher.poll() is None:
        now = time.monotonic() - started
        if now >= next_scan:
            services |= instance_services(instance)
            next_scan = now + 30.0
        if events and now >= events[0][0]:
            _, kind, what = events.pop(0)
            if kind == "kill":
                targets = [(pid, argv) for pid, argv in children(launcher.pid)
                           + [(p.pid, argv) for p, argv in restarted if p.poll() is None]
                           if role(argv) == what and alive(pid)]
                if targets:
                    pid, argv = targets[0]
                    kill_log.append({"who": what, "at_s": round(now, 1),
                                     "report_cycles": report_cycles(report_path)})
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
    launcher.wait()
    reader.join(timeout=10)
    output = "".join(output_lines)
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

    time.sleep(5)  # the simulator's dead-node cleaner and the last nodes' exits
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    faults = [f for f in report.get("faults", []) if isinstance(f, dict)]
    lost = sum(1 for f in faults if f.get("kind") == "policy_lost")
    standby_faults = sum(1 for f in faults if f.get("kind") == "standby_lost")
    fault_kind = {"policy": "policy_lost", "standby": "standby_lost"}
    # Each kill is matched to a fault of its kind within 30 s of ticks after the cycles the
    # report gave when it was sent (that report is at most a few seconds old); each fault
    # answers one kill.
    used = set()
    unmatched = []
    for kill in kill_log:
        low, high = kill["report_cycles"], kill["report_cycles"] + 3000 + 1000
        match = next((i for i, f in enumerate(faults) if i not in used
                      and f.get("kind") == fault_kind[kill["who"]]
                      and low <= f.get("tick", -1) <= high), None)
        if match is None:
            unmatched.append(kill)
        else:
            used.add(match)
            kill["fault_tick"] = faults[match]["tick"]
    memory = report.get("memory", [])
    long_enough = [m for m in memory if m["last_s"] - m["first_s"] >= 0.1 * args.duration]

    def flat(m):
        return m["last_kib"] <= max(m["first_kib"] * 1.1, m["first_kib"] + 1024)
    services |= instance_services(instance)
    left_services = sorted(instance_services(instance))

    checks = {
        "completed": launcher.returncode == 0 and wall <= args.duration + 60,
        "no process hung": not hung,
        "every bad swap refused": all(s["exit"] == 2 and "rejected" in s["line"]
                                      for s in swap_results)
                                  and len(swap_results) == args.bad_swaps,
        "every kill listed (policy_lost / standby_lost)": not unmatched
                                                           and sum(done_kills.values()) == args.kills,
        "no shared memory left": not left_services and not shm_entries(services),
        "the report has every process's memory": {"simulator", "policy", "standby", "launcher"}
                                                 <= {m["role"] for m in memory},
        "flat memory in every process": bool(long_enough) and all(flat(m) for m in long_enough),
    }
    summary = {
        "duration_s": args.duration, "wall_s": round(wall, 1), "seed": args.seed,
        "wait": args.wait, "kills": done_kills, "kill_log": kill_log, "unmatched": unmatched,
        "bad_swaps": swap_results, "exit": launcher.returncode,
        "policy_lost_faults": lost, "standby_lost_faults": standby_faults,
        "faults": len(faults), "faults_dropped": report.get("faults_dropped"),
        "report_state": report.get("state"), "cycles": report.get("cycles"),
        "deadline_misses": report.get("deadline_misses"),
        "standby_answers": report.get("standby_answers"),
        "memory": memory, "services_seen": len(services),
        "leftover_services": left_services, "leftover_shm": shm_entries(services),
        "hung": hung, "checks": checks,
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
