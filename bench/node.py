"""Benchmark of the live gem_node: end-to-end latency, query-service latency and memory over a looped replay.

Starts ``python -m gem_ros.node`` on a private graph, loops synthetic keyframes (six JPEG cameras +
odometry, stamps 0.5 s apart, looping back in time every ``--loop`` seconds like a looped bag; the JPEGs are
encoded once up front, as a bag holds them, and sent ``--camera-gap`` apart, as a rig's cameras fire) for
``--duration`` seconds, and measures:

- end-to-end latency: wall time from publishing the newest camera message of a keyframe to receiving
  the last of its occupancy clouds (all horizons); also the node's own figure from /diagnostics
  (``last_latency_ms``: from the frame being complete in the node to its last cloud published), which
  leaves out DDS delivery and this process's deserialisation of the clouds;
- service latency of ``~/query_occupancy`` at a random t in (0, 3] s;
- ``machine_probe_ms``: a fixed single-thread workload timed before the node starts (the host's speed), and
  ``machine_probe_ms_end`` after the replay (a VM whose speed drifts shows here);
- the node's VmRSS, sampled every keyframe after a warm-up: growth in percent = median of the last minute
  over the median of the first minute (the resident set breathes by a few percent with each keyframe's
  transient clouds and tensors, so single first/last samples are mostly noise; they, the minimum and the
  maximum are reported too).

Usage: ``python -m bench.node [--duration 600] [--preset SMALL] [--json]``; --json prints one object per
line (one per report interval, with the medians of that interval as well as the cumulative ones, then a
summary with "final": true).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from pathlib import Path

from gem_msgs.srv import QueryOccupancy
from sensor_msgs.msg import PointCloud2

from gem_core.config import FORECAST_HORIZONS
from gem_core.ingest.sync import NS
from gem_core.config import PRESETS
from gem_core.machine import machine_info
from gem_ros.topics import occupancy_topic
from gem_tools.harness import GraphProbe, NodeProcess, SyntheticCameras, diagnostic_values, private_domain_id


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def machine_probe_ms() -> float:
    """Median ms of a fixed single-thread workload (1024² float32 matmuls): the host's speed when the run
    starts, so that figures from a VM whose speed drifts can be compared."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a = torch.randn(1024, 1024, generator=torch.Generator().manual_seed(0))
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            for _ in range(4):
                a @ a
            times.append((time.perf_counter() - t0) * 1e3)
        return round(statistics.median(times), 1)
    finally:
        torch.set_num_threads(threads)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of looped replay (default 600)")
    ap.add_argument("--preset", default="SMALL")
    ap.add_argument("--num-gaussians", type=int, default=0, help="override Q (0 = preset)")
    ap.add_argument("--image", type=int, nargs=2, default=(0, 0), metavar=("H", "W"), help="network input (0 0 = preset)")
    ap.add_argument("--source", type=int, nargs=2, default=(450, 800), metavar=("H", "W"), help="camera image size")
    ap.add_argument("--rate", type=float, default=2.0, help="keyframes per second of wall time")
    ap.add_argument("--loop", type=float, default=20.0, help="s of stamps before looping back (bag length)")
    ap.add_argument("--camera-gap", type=float, default=0.008,
                    help="s of wall time between the six cameras' images of a frame (their stamps are equal)")
    ap.add_argument("--splat-backend", default="auto")
    ap.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra gem_node parameter (repeatable), e.g. --param num_threads:=1")
    ap.add_argument("--interval", type=float, default=30.0, help="s between reports")
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--samples", type=Path, help="also write every measurement (wall time since the start, kind, "
                    "ms) to this JSON-lines file, to see when the slow ones happened")
    args = ap.parse_args(argv)

    ros_args = ["-p", f"preset:={args.preset}", "-p", f"splat_backend:={args.splat_backend}",
                "-p", f"model_num_gaussians:={args.num_gaussians}", "-p", f"model_image_size:=[{args.image[0]}, {args.image[1]}]"]
    for extra in args.param:
        ros_args += ["-p", extra]
    domain = private_domain_id()
    horizons = [occupancy_topic(h, "/gem_node") for h in FORECAST_HORIZONS]
    rig = SyntheticCameras(width=args.source[1], height=args.source[0])
    rng = random.Random(0)

    def report(obj: dict) -> None:
        print(json.dumps({**obj, **machine_info()}) if args.json else "  ".join(f"{k}={v}" for k, v in obj.items()), flush=True)

    probe_ms = machine_probe_ms()
    # The looped frames' JPEGs, encoded once before the node starts: a bag replay sends stored bytes, it does
    # not encode, so the encoding (~50 ms of CPU per frame of six 450x800 images) must not compete with the node.
    stamps = [1_000 * NS + i * NS // 2 for i in range(max(1, int(args.loop * 2)))]
    encoded = {s: {cam: rig.image_msg(cam, s) for cam in range(len(rig.cameras))} for s in stamps}
    with NodeProcess(domain, ros_args) as node, GraphProbe(domain, "gem_bench") as probe:
        for topic in horizons:
            probe.subscribe(PointCloud2, topic, depth=10)
        probe.subscribe_diagnostics()
        if not probe.wait_for_inputs_matched(120.0):
            raise SystemExit(f"gem_node did not come up:\n{node.output()}")
        sent: dict[int, float] = {}       # observation stamp -> wall time its last camera message was sent
        e2e: list[float] = []
        service: list[float] = []
        rss: list[tuple[float, int]] = []
        start = time.monotonic()
        next_report = start + args.interval
        k = 0
        seen: set[int] = set()
        arrivals: dict[int, dict[str, float]] = {}   # observation stamp -> {horizon topic: arrival time}
        node_latency: dict[str, float] = {}          # inference count -> the node's own latency (diagnostics)
        marks = {"e2e": 0, "service": 0, "stages": set()}  # where the current report interval starts
        stage_ms: dict[str, dict[str, float]] = {}   # stage -> inference count -> ms (diagnostics)
        with_history: set[tuple[int, int]] = set()   # (pass, stamp) of keyframes with 2 s of history in their pass
        forecast: set[tuple[int, int]] = set()       # ... of those whose every cloud arrived
        samples: list[tuple[float, str, float]] = []   # (s since start, kind, ms) for --samples
        query_parts: dict[str, dict[str, float]] = {}  # wait / compute / reply -> call -> ms (diagnostics)
        sent_pass: dict[int, int] = {}               # stamp -> the pass of the loop it was last sent in
        history_frames = PRESETS[args.preset].num_history  # the model's T frames (2 s at 2 Hz), this one included
        while time.monotonic() - start < args.duration:
            stamp = stamps[k % len(stamps)]
            sent_pass[stamp] = k // len(stamps)
            if k % len(stamps) >= history_frames - 1:
                with_history.add((k // len(stamps), stamp))
            probe.publish_frame(rig, stamp, images=encoded[stamp], gap_s=args.camera_gap)
            sent[stamp] = time.monotonic()
            seen.discard(stamp)          # a looped stamp is a new observation
            arrivals.pop(stamp, None)
            k += 1
            tick = time.monotonic() + 1.0 / args.rate
            # Latency of every observation whose clouds have all arrived (they may arrive over several loop
            # iterations: arrival times are collected per observation until the last horizon is in).
            with probe._cv:
                for t in horizons:
                    for msg, a in zip(probe.received[t], probe.arrival[t]):
                        arrivals.setdefault(msg.header.stamp.sec * NS + msg.header.stamp.nanosec, {})[t] = a
                    probe.received[t].clear()
                    probe.arrival[t].clear()
                diags, probe.received["/diagnostics"][:] = list(probe.received["/diagnostics"]), []
            for obs, got in list(arrivals.items()):
                if len(got) == len(horizons):
                    if obs in sent and obs not in seen:
                        e2e.append(max(got.values()) - sent[obs])
                        samples.append((round(sent[obs] - start, 3), "e2e", round(e2e[-1] * 1e3, 1)))
                        seen.add(obs)
                        forecast.add((sent_pass[obs], obs))
                    del arrivals[obs]
            for msg in diags:
                values = diagnostic_values(msg)
                for item in filter(None, values.get("last_query_ms", "").split(",")):
                    name, ms = item.split("=")
                    query_parts.setdefault(name, {})[values.get("query_calls", str(len(service)))] = float(ms)
                if values.get("last_latency_ms"):
                    node_latency[values.get("inferences", "")] = float(values["last_latency_ms"]) / 1e3
                    for item in filter(None, values.get("last_stage_ms", "").split(",")):
                        name, ms = item.split("=")
                        stage_ms.setdefault(name, {})[values.get("inferences", "")] = float(ms)
            if len(seen) > 1000:
                seen.clear()
            sent = {s: w for s, w in sent.items() if time.monotonic() - w < 30.0}
            arrivals = {o: g for o, g in arrivals.items() if o in sent}
            if k % 4 == 0 and e2e:
                t0 = time.monotonic()
                resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                                  QueryOccupancy.Request(time_from_observation=rng.uniform(0.05, 3.0)), timeout=30.0)
                if resp.success:
                    service.append(time.monotonic() - t0)
                    samples.append((round(t0 - start, 3), "query", round(service[-1] * 1e3, 1)))
            r = node.rss_kib()
            if r is not None and time.monotonic() - start > min(30.0, args.duration / 4):
                rss.append((time.monotonic() - start, r))
            if time.monotonic() >= next_report:
                next_report += args.interval
                fresh = {name: [ms for n, ms in v.items() if n not in marks["stages"]] for name, v in stage_ms.items()}
                report({"elapsed_s": round(time.monotonic() - start, 1), "keyframes_sent": k,
                        "e2e_ms_p50": round(_pct(e2e, 0.5) * 1e3, 1), "service_ms_p50": round(_pct(service, 0.5) * 1e3, 1),
                        "interval_e2e_ms_p50": round(_pct(e2e[marks["e2e"]:], 0.5) * 1e3, 1),
                        "interval_service_ms_p50": round(_pct(service[marks["service"]:], 0.5) * 1e3, 1),
                        "interval_stage_ms_p50": {name: round(_pct(v, 0.5), 1) for name, v in fresh.items() if v},
                        "interval_node_latency_ms_p50": round(_pct([x for n, x in node_latency.items()
                                                                     if n not in marks["stages"]], 0.5) * 1e3, 1),
                        "rss_mib": round((rss[-1][1] if rss else 0) / 1024, 1)})
                marks = {"e2e": len(e2e), "service": len(service),
                         "stages": {n for v in stage_ms.values() for n in v} | set(node_latency)}
            time.sleep(max(0.0, tick - time.monotonic()))
        window = min(60.0, (rss[-1][0] - rss[0][0]) / 4) if len(rss) >= 2 else 0.0
        first = [r for t, r in rss if t <= rss[0][0] + window]
        last = [r for t, r in rss if t >= rss[-1][0] - window]
        growth = (100.0 * (statistics.median(last) - statistics.median(first)) / statistics.median(first)
                  if len(rss) >= 2 else float("nan"))
        probe_end_ms = machine_probe_ms()  # after the replay (the node is idle now)
        if args.samples is not None:
            args.samples.write_text("".join(json.dumps({"t_s": t, "kind": kind, "ms": ms}) + "\n"
                                            for t, kind, ms in samples), encoding="utf-8")
        report({"final": True, "preset": args.preset, "duration_s": args.duration,
                "machine_probe_ms": probe_ms, "machine_probe_ms_end": probe_end_ms, "keyframes_sent": k,
                "forecasts_measured": len(e2e),
                # keyframes sent with 2 s of history in their pass of the loop, and how many of them were forecast
                # (every horizon's cloud received); the last few may still be in flight when the run ends
                "keyframes_with_history": len(with_history), "keyframes_forecast": len(forecast & with_history),
                "e2e_ms_mean": round(statistics.fmean(e2e) * 1e3, 1) if e2e else None,
                "e2e_ms_p50": round(_pct(e2e, 0.5) * 1e3, 1), "e2e_ms_p95": round(_pct(e2e, 0.95) * 1e3, 1),
                "node_inferences": len(node_latency),
                "node_latency_ms_p50": round(_pct(list(node_latency.values()), 0.5) * 1e3, 1),
                "node_stage_ms_p50": {k: round(_pct(list(v.values()), 0.5), 1) for k, v in stage_ms.items()},
                "service_calls": len(service),
                # the node's split of its last answered query, sampled once per diagnostics message
                "node_query_ms_p50": {k: round(_pct(list(v.values()), 0.5), 1) for k, v in query_parts.items()},
                "node_query_ms_p95": {k: round(_pct(list(v.values()), 0.95), 1) for k, v in query_parts.items()},
                "service_ms_p50": round(_pct(service, 0.5) * 1e3, 1), "service_ms_p95": round(_pct(service, 0.95) * 1e3, 1),
                "rss_first_mib": round(rss[0][1] / 1024, 1) if rss else None,
                "rss_last_mib": round(rss[-1][1] / 1024, 1) if rss else None,
                "rss_min_mib": round(min(r for _, r in rss) / 1024, 1) if rss else None,
                "rss_max_mib": round(max(r for _, r in rss) / 1024, 1) if rss else None,
                "rss_first_minute_median_mib": round(statistics.median(first) / 1024, 1) if rss else None,
                "rss_last_minute_median_mib": round(statistics.median(last) / 1024, 1) if rss else None,
                "rss_samples": len(rss),
                "rss_growth_pct": round(growth, 2)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
