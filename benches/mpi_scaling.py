#!/usr/bin/env python3
"""The distributed trainer's scaling on this machine, and the model fitted from it
(docs/TRAINER.md, "Beyond one machine").

Trains the forehand experiment from scratch for --updates updates in each configuration,
alternating them --rounds times (the machine is shared: medians over rounds):

  alone-2t   one process, 2 threads (the default build's way)
  mpi-1      mpirun -n 1, 1 thread
  mpi-2      mpirun -n 2, 1 thread each
  mpi-3      mpirun -n 3, 1 thread each (oversubscribed on 2 cores)

and prints, as JSON: updates/s of each (from the metrics log's wall time, first update
left out), the CPU seconds per update of all the job's processes (the work, whatever
the machine's load), the per-update costs rank 0 reports (its own rollouts, waiting, encoding and
decoding, broadcast, bytes), the model's inputs and its prediction for mpi-3.

    cargo build --release -p trainer --features mpi
    cargo run --release -p rally-benches --bin es_wire > /tmp/es_wire.json
    mpirun -n 2 target/release/mpi_bench > /tmp/mpi_bench.json
    python3 benches/mpi_scaling.py --es-wire /tmp/es_wire.json --mpi-bench /tmp/mpi_bench.json
"""

import argparse
import json
import math
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile

TRAFFIC = re.compile(
    r"over (\d+) ranks, per update \((\d+) batches in (\d+) updates\): broadcast (\d+) bytes "
    r"to each rank, each other rank sent (\d+) bytes; rank 0's own rollouts ([\d.]+) ms, "
    r"waiting for the others ([\d.]+) ms, encoding and decoding ([\d.]+) ms, broadcast "
    r"([\d.]+) ms"
)
ALONE = re.compile(r"on 1 rank, per update \((\d+) batches in (\d+) updates\): rollouts ([\d.]+) ms")


def mpirun(ranks):
    command = ["mpirun", "--oversubscribe", "-n", str(ranks)]
    if os.geteuid() == 0:
        command.insert(1, "--allow-run-as-root")
    return command


def run(config, trainer, args, updates):
    out = tempfile.mkdtemp(prefix="rally-mpi-scaling-")
    try:
        prefix = mpirun(config["ranks"]) if config["ranks"] else []
        command = prefix + [trainer, "train", "--config", args.config, "--out", out,
                            "--updates", str(updates), "--threads", str(config["threads"])]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        done = subprocess.run(command, capture_output=True, text=True, check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        walls = [json.loads(line)["wall_s"]
                 for line in open(os.path.join(out, "metrics.jsonl")) if line.strip()]
        # CPU seconds of every process of the job per update (start-up included): the work,
        # whatever the machine's load; the wall time per update is what the load leaves.
        result = {"update_s": (walls[-1] - walls[0]) / (len(walls) - 1),
                  "cpu_s_per_update": cpu / len(walls)}
        m = TRAFFIC.search(done.stdout)
        if m:
            result.update({
                "broadcast_bytes": int(m[4]), "sent_bytes_per_rank": int(m[5]),
                "own_rollouts_s": float(m[6]) / 1e3, "wait_s": float(m[7]) / 1e3,
                "serialize_s": float(m[8]) / 1e3, "broadcast_s": float(m[9]) / 1e3,
            })
        m = ALONE.search(done.stdout)
        if m:
            result["own_rollouts_s"] = float(m[3]) / 1e3
        return result
    finally:
        shutil.rmtree(out, ignore_errors=True)


def median_of(results):
    keys = results[0].keys()
    return {k: statistics.median(r[k] for r in results) for k in keys}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trainer", default="target/release/trainer")
    parser.add_argument("--config", default="experiments/forehand.toml")
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cores", type=int, default=os.cpu_count())
    parser.add_argument("--es-wire", help="es_wire's JSON (regeneration, decoding costs)")
    parser.add_argument("--mpi-bench", help="mpi_bench's JSON at -n 2 (latency, bandwidth)")
    parser.add_argument("--measured", help="a previous run's JSON: refit the model only")
    args = parser.parse_args()
    if args.measured:
        measured = json.load(open(args.measured))["measured"]
        print(json.dumps({"measured": measured, "model": model(measured, args)}, indent=1))
        return

    configs = {
        "alone-2t": {"ranks": 0, "threads": 2},
        "mpi-1": {"ranks": 1, "threads": 1},
        "mpi-2": {"ranks": 2, "threads": 1},
        "mpi-3": {"ranks": 3, "threads": 1},
    }
    results = {name: [] for name in configs}
    for round_ in range(args.rounds):
        for name, config in configs.items():
            results[name].append(run(config, args.trainer, args, args.updates))
            print(f"round {round_ + 1}: {name} {results[name][-1]}", file=sys.stderr)
    measured = {name: median_of(rs) for name, rs in results.items()}
    for m in measured.values():
        m["updates_per_s"] = 1.0 / m["update_s"]

    print(json.dumps({"measured": measured, "model": model(measured, args)}, indent=1))


def model(measured, args):
    """T(R) = serial + rollouts * share(R) + regenerate * share(R) + comm(R):

    serial      rank 0's own work per update besides its rollouts (the ES step with its
                regeneration of all N perturbation vectors, the log, checkpoints): mpi-1's
                update time less its rollouts;
    rollouts    an update's rollouts on one core (mpi-1's);
    share(R)    the largest share of the N directions, ceil(N / R) / N, and at least
                R / cores of it when R ranks share fewer cores (oversubscribed);
    regenerate  the other ranks regenerate their share of the vectors (es_wire's figure,
                R > 1 only; rank 0 waits for them);
    comm(R)     broadcast, the answers, decoding: fitted at R = 2 from rank 0's reported
                broadcast, encoding/decoding and waiting (less the follower's larger share),
                then c * (R - 1) (rank 0 receives one answer a rank).
    Fitted on mpi-1 and mpi-2; mpi-3 (oversubscribed) checks the prediction."""
    wire = json.load(open(args.es_wire)) if args.es_wire else {}
    n = wire.get("directions", 125)
    top = wire.get("top_directions", n)
    regenerate = wire.get("regenerate_perturbations_s", 0.0)
    one, two, three = measured["mpi-1"], measured["mpi-2"], measured["mpi-3"]
    serial = one["update_s"] - one["own_rollouts_s"]
    rollouts = one["own_rollouts_s"]

    def share(ranks, cores):
        largest = math.ceil(n / ranks) / n
        return largest * max(1.0, ranks / cores)

    # At R = 2 rank 0 has the larger share (63 of 125): its wait is the follower's
    # regeneration and the transfer, not rollouts.
    comm_2 = two["broadcast_s"] + two["serialize_s"] + max(
        0.0, two["wait_s"] - regenerate * math.ceil(n / 2) / n)
    c = comm_2

    def predict(ranks, cores):
        extra = regenerate * math.ceil(n / ranks) / n if ranks > 1 else 0.0
        return (serial_at(serial, regenerate, n, top, ranks) + rollouts * share(ranks, cores)
                + extra + c * (ranks - 1))

    out = {
        "directions": n,
        "serial_s": serial,
        "rollouts_one_core_s": rollouts,
        "regenerate_s": regenerate,
        "comm_per_extra_rank_s": c,
        "predicted": {f"mpi-{r}": predict(r, args.cores) for r in (1, 2, 3)},
        "measured": {f"mpi-{r}": measured[f"mpi-{r}"]["update_s"] for r in (1, 2, 3)},
    }
    out["mpi3_prediction_error"] = out["predicted"]["mpi-3"] / three["update_s"] - 1.0
    # A rank with a core of its own takes the CPU time of the work: mpi-1's CPU seconds per
    # update (its start-up spread over the updates) less the serial part.
    cpu_rollouts = one.get("cpu_s_per_update", one["update_s"]) - serial
    out["rollouts_one_core_cpu_s"] = cpu_rollouts
    out["cores_the_job_got"] = {name: m["cpu_s_per_update"] / m["update_s"]
                                for name, m in measured.items() if "cpu_s_per_update" in m}
    if args.mpi_bench:
        out["cluster"] = cluster(json.load(open(args.mpi_bench)), wire, serial, cpu_rollouts, n, top)
    return out


def serial_at(serial, regenerate, n, top, ranks):
    """Rank 0's serial work on R ranks: one process regenerates all N directions before
    its rollouts; rank 0 of R regenerates its own share then, and in the step the kept
    directions (top of N) that are not its own."""
    if ranks == 1:
        return serial
    own = math.ceil(n / ranks) / n
    return serial - regenerate + regenerate * (own + top / n * (1.0 - own))


def cluster(bench, wire, serial, rollouts, n, top):
    """The projection to R ranks on R cores of a cluster: rollouts and regeneration by the
    largest share, rank 0's serial work, a binomial-tree broadcast of the order
    (ceil(log2 R) steps of latency + bytes / bandwidth), the answers (R - 1 messages into
    rank 0, the update's outcome bytes over its link) and their decoding. Latency and
    bandwidth: this machine's shared memory (from mpi_bench), and two networks' usual
    figures (assumptions, not measurements)."""
    trips = {(t["broadcast_bytes"], t["answer_bytes"]): t["round_trip_s"]
             for t in bench["round_trips"]}
    small = trips[(488, 1)]
    latency = small / 2
    bandwidth = (144_750 - 1) / max(trips[(488, 144_750)] - small, 1e-9)
    order = wire.get("order_bytes", 4054) + 407
    outcomes = wire.get("outcome_bytes_per_update", 289_505)
    decode = wire.get("decode_outcomes_s", 1e-4) + wire.get("merge_statistics_s", 0.0)
    regenerate = wire.get("regenerate_perturbations_s", 0.0)
    links = {
        "shared memory (measured)": (latency, bandwidth),
        "InfiniBand-class (2 us, 10 GB/s)": (2e-6, 10e9),
        "10 GbE (30 us, 1.2 GB/s)": (30e-6, 1.2e9),
    }
    rows = {}
    for name, (alpha, beta) in links.items():
        row = {}
        crossover = serial_bound = None
        for ranks in range(1, 1025):
            largest = math.ceil(n / ranks) / n
            compute = rollouts * largest + (regenerate * largest if ranks > 1 else 0.0)
            comm = 0.0
            if ranks > 1:
                comm = (math.ceil(math.log2(ranks)) * (alpha + order / beta)
                        + (ranks - 1) * alpha + outcomes * (ranks - 1) / ranks / beta + decode)
            rank0 = serial_at(serial, regenerate, n, top, ranks)
            total = rank0 + compute + comm
            if crossover is None and comm > rollouts * largest:
                crossover = ranks
            if serial_bound is None and rank0 > rollouts * largest:
                serial_bound = ranks
            if ranks in (1, 16, 128, 1024):
                row[str(ranks)] = {"update_s": total, "updates_per_s": 1 / total,
                                   "comm_s": comm, "rollouts_s": rollouts * largest,
                                   "serial_s": rank0}
        row["communication_exceeds_rollouts_at"] = crossover
        row["serial_exceeds_rollouts_at"] = serial_bound
        row["latency_s"], row["bandwidth_bytes_per_s"] = alpha, beta
        rows[name] = row
    return rows


if __name__ == "__main__":
    main()
