"""`python -m clients`: the service from a terminal.

    python -m clients pose LEFT RIGHT [--box1 x0,y0,x1,y1 --box2 ...] [--hand left] [--json]
    python -m clients stream --video1 A.mp4 --video2 B.mp4      (or --camera1 0 --camera2 1)
    python -m clients adapt --layout NAME --pairs DIR --wait
    python -m clients bundles [--activate ID | --rollback | --delete ID | --upload F | --download ID]
    python -m clients layout [--set NAME [--intrinsics FILE.json]]
    python -m clients status

The service: --url or S2DHAND_URL (default http://127.0.0.1:8000); the admin token: --token or
S2DHAND_ADMIN_TOKEN. Exit codes: 0 ok, 1 the service refused the request, 2 bad usage or a
local file, 3 service not reachable, 4 admin token missing or wrong, 5 service unavailable
(overloaded, no bundle), 6 an adaptation finished other than done (or done, and its
bundle could not be activated). `adapt --wait` returns once the job has ended and, when done,
its bundle's activation is known."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TextIO

from clients import errors as E
from clients import models as M
from clients.client import DEFAULT_URL, Client
from clients.inputs import read_file

JOINTS = ("wrist", "thumb_mcp", "thumb_pip", "thumb_dip", "thumb_tip", "index_mcp", "index_pip", "index_dip",
          "index_tip", "middle_mcp", "middle_pip", "middle_dip", "middle_tip", "ring_mcp", "ring_pip", "ring_dip",
          "ring_tip", "little_mcp", "little_pip", "little_dip", "little_tip")
EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_AUTH, EXIT_UNAVAILABLE, EXIT_JOB = 0, 1, 2, 3, 4, 5, 6


def _box(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a box is x0,y0,x1,y1 in pixels") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"{text!r}: a box is 4 numbers x0,y0,x1,y1")
    return values


def joints_table(result: M.PoseResult) -> str:
    """The fused joints (view 1's frame, mm) and both views' 2D joints, one row per joint."""
    lines = [f"bundle {result.bundle_id}  layout {result.layout}  hand {result.hand}  "
             f"disagreement {'-' if result.disagreement_deg is None else f'{result.disagreement_deg:.1f}'} deg  "
             f"{result.timings.total_ms:.0f} ms  "
             + "  ".join(f"view {k} {'hand' if v.hand_found else 'NO HAND'} (quality {v.quality:.1f})"
                         for k, v in ((1, result.view1), (2, result.view2))),
             f"{'#':>2} {'joint':<11} {'x mm':>8} {'y mm':>8} {'z mm':>8} "
             f"{'u1 px':>7} {'v1 px':>7} {'u2 px':>7} {'v2 px':>7} {'conf':>5}"]
    for i, (xyz, uv1, uv2) in enumerate(zip(result.fused.view1_mm, result.view1.uv_px, result.view2.uv_px)):
        conf = min(result.view1.confidence[i], result.view2.confidence[i])
        lines.append(f"{i:>2} {JOINTS[i] if i < len(JOINTS) else '?':<11} {xyz[0]:8.1f} {xyz[1]:8.1f} {xyz[2]:8.1f} "
                     f"{uv1[0]:7.1f} {uv1[1]:7.1f} {uv2[0]:7.1f} {uv2[1]:7.1f} {conf:5.2f}")
    return "\n".join(lines)


def _print_json(obj, out: TextIO) -> None:
    out.write(json.dumps(asdict(obj) if hasattr(obj, "__dataclass_fields__") else obj, indent=2) + "\n")


# --------------------------------------------------------------------------- commands
def cmd_pose(c: Client, a, out: TextIO) -> int:
    r = c.pose(a.left, a.right, box1=a.box1, box2=a.box2, hand=a.hand, hand_scale_mm=a.hand_scale_mm)
    _print_json(r, out) if a.json else out.write(joints_table(r) + "\n")
    return EXIT_OK


def _progress_line(job: M.Job, width: int = 30) -> str:
    frac = job.fraction
    bar = "#" * int(round((frac or 0) * width))
    step = f"{job.progress.get('step', 0)}/{job.progress.get('total', '?')}" if job.progress else "-"
    state = "activating" if job.activation == "pending" else job.state
    return f"\r{job.id[:12]} [{bar:<{width}}] {step:>9} {state:<11}"


def _json_object(text: str, what: str) -> dict:
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise E.InvalidArgument(f"{what}: not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise E.InvalidArgument(f"{what}: a JSON object, got {text!r}")
    return value


def cmd_adapt(c: Client, a, out: TextIO) -> int:
    settings = _json_object(a.settings, "--settings") if a.settings else None
    job = c.adapt(a.layout, pairs=a.pairs, source=a.source, dataset=a.dataset, settings=settings,
                  activate=not a.no_activate)
    if not a.wait:
        _print_json(job, out) if a.json else out.write(f"job {job.id} {job.state} (layout {job.layout})\n")
        return EXIT_OK
    err = sys.stderr
    job = c.wait(job.id, timeout_s=a.timeout, poll_s=a.poll,
                 on_progress=lambda j: (err.write(_progress_line(j)), err.flush()))
    err.write("\n")
    if a.json:
        _print_json(job, out)
    else:
        out.write(f"job {job.id} {job.state}" + (f": bundle {job.bundle}" + (" (active)" if job.activated else "")
                                                 if job.bundle else "") + (f"; {job.error}" if job.error else "")
                  + (f"; not activated: {job.activation_error}" if job.activation == "failed" else "") + "\n")
    return EXIT_OK if job.state == "done" and job.activation != "failed" else EXIT_JOB


def cmd_bundles(c: Client, a, out: TextIO) -> int:
    if a.activate:
        _print_json(c.activate_bundle(a.activate), out)
    elif a.rollback:
        _print_json(c.rollback(), out)
    elif a.delete:
        c.delete_bundle(a.delete)
        out.write(f"deleted {a.delete}\n")
    elif a.upload:
        info = c.upload_bundle(a.upload, activate=a.and_activate)
        out.write(f"stored {info.bundle_id}{' (active)' if info.active else ''}\n")
    elif a.download:
        path = c.download_bundle(a.download, a.out or Path.cwd())
        out.write(f"wrote {path}\n")
    else:
        listing = c.bundles()
        if a.json:
            _print_json(listing, out)
        else:
            for b in listing.bundles:
                mark = "*" if b.active else ("<" if b.previous else " ")
                out.write(f"{mark} {b.bundle_id:<40} {b.layout:<16} {b.precision:<5} {b.created}\n")
    return EXIT_OK


def cmd_layout(c: Client, a, out: TextIO) -> int:
    if a.set:
        intr = (_json_object(read_file(a.intrinsics, "intrinsics JSON file").decode("utf-8", "replace"),
                             a.intrinsics) if a.intrinsics else None)
        layout = c.set_layout(a.set, intr)
    else:
        layout = c.layout()
    if a.json:
        _print_json(layout, out)
    else:
        al = layout.alarm
        out.write(f"layout {layout.name}  intrinsics {'yes' if layout.intrinsics else 'no'}\n"
                  f"alarm {'CHANGED since ' + str(al.since) if al.changed else 'quiet'}  requests {al.requests}  "
                  f"reference {'ready' if al.reference_ready else 'not yet'}\n")
    return EXIT_OK


def cmd_status(c: Client, a, out: TextIO) -> int:
    health = c.health()
    try:
        ready = c.ready()
        line = f"ready: bundle {ready.bundle_id} (layout {ready.layout})"
    except E.Unavailable as exc:
        line = f"not ready: {exc.message}"
    layout = c.layout()
    out.write(f"{c.base_url}: {health.status}; {line}; alarm {'CHANGED' if layout.alarm.changed else 'quiet'}\n")
    if c.token:
        for j in c.jobs(limit=5).jobs:
            out.write(f"  job {j.id} {j.layout} {j.state} {j.progress.get('step', 0)}/{j.progress.get('total', '?')}\n")
    return EXIT_OK


def cmd_stream(c: Client, a, out: TextIO) -> int:
    """Synchronised frames of two videos (or cameras) sent one pair at a time, with a live line."""
    try:
        import cv2  # only this command needs OpenCV
    except ImportError:
        raise RuntimeError("stream needs OpenCV: pip install opencv-python-headless") from None
    sources = [a.video1 if a.video1 is not None else a.camera1, a.video2 if a.video2 is not None else a.camera2]
    if None in sources:
        raise E.InvalidArgument("stream: give --video1 and --video2, or --camera1 and --camera2")
    caps = [cv2.VideoCapture(int(s) if isinstance(s, int) else str(s)) for s in sources]
    for s, cap in zip(sources, caps):
        if not cap.isOpened():
            if isinstance(s, str) and not Path(s).exists():
                raise E.LocalFileNotFound(f"{s}: no such video file", s)
            raise E.LocalFileUnreadable(f"{s}: cannot open this video or camera", str(s))
    stream_id, n, start, lat = f"cli-{os.getpid()}", 0, time.monotonic(), []
    try:
        while a.frames is None or n < a.frames:
            grabbed = [cap.grab() for cap in caps]  # grab both first: the closest moments
            if not all(grabbed):
                break
            frames = [cap.retrieve()[1] for cap in caps]
            jpgs = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                    for f in frames]
            t0 = time.monotonic()
            # The boxes given go with the first pair; later pairs take the stream's (the last answer's joints).
            first = n == 0
            r = c.pose(jpgs[0], jpgs[1], box1=a.box1 if first else None, box2=a.box2 if first else None,
                       hand=a.hand, stream=stream_id)
            lat.append((time.monotonic() - t0) * 1000)
            n += 1
            fps = n / max(time.monotonic() - start, 1e-9)
            sys.stderr.write(f"\rframe {n:>6}  {fps:5.1f} fps  latency {lat[-1]:6.1f} ms "
                             f"(server {r.timings.total_ms:5.1f})  "
                             f"disagreement {'-' if r.disagreement_deg is None else f'{r.disagreement_deg:5.1f}'} deg ")
            sys.stderr.flush()
            if a.json:
                out.write(json.dumps({"frame": n, "fused_view1_mm": r.fused.view1_mm, "latency_ms": lat[-1],
                                      "box_source": r.view1.box_source}) + "\n")
    finally:
        for cap in caps:
            cap.release()
    sys.stderr.write("\n")
    if lat:
        srt = sorted(lat)
        out.write(f"{n} pairs, {n / (time.monotonic() - start):.1f} fps, latency median {srt[len(srt) // 2]:.1f} ms\n")
    return EXIT_OK


# --------------------------------------------------------------------------- parser, main
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients", description="The S2DHand hand-pose service from a terminal.",
                                epilog="exit codes: 0 ok, 1 refused, 2 usage/local file, 3 not reachable, "
                                       "4 bad or missing token, 5 unavailable, 6 adaptation not done")
    p.add_argument("--url", default=os.environ.get("S2DHAND_URL", DEFAULT_URL), help="the service (env S2DHAND_URL)")
    p.add_argument("--token", default=None, help="admin token (env S2DHAND_ADMIN_TOKEN)")
    p.add_argument("--timeout", dest="http_timeout", type=float, default=60.0, help="seconds per request")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("pose", help="the 3D pose of one pair of images")
    s.add_argument("left", help="view 1's image (PNG or JPEG)")
    s.add_argument("right", help="view 2's image")
    for k in ("box1", "box2"):
        s.add_argument(f"--{k}", type=_box, help="hand box x0,y0,x1,y1 px (default: the whole image)")
    s.add_argument("--hand", choices=("right", "left"), default="right")
    s.add_argument("--hand-scale-mm", type=float, default=None, help="wrist to middle-MCP bone, mm")
    s.add_argument("--json", action="store_true", help="the whole answer as JSON")
    s.set_defaults(run=cmd_pose)

    s = sub.add_parser("stream", help="two videos or cameras, pair by pair, with a live fps/latency line")
    s.add_argument("--video1"), s.add_argument("--video2")
    s.add_argument("--camera1", type=int), s.add_argument("--camera2", type=int)
    for k in ("box1", "box2"):
        s.add_argument(f"--{k}", type=_box, help="first box; later frames follow the stream's last answer")
    s.add_argument("--hand", choices=("right", "left"), default="right")
    s.add_argument("--frames", type=int, default=None, help="stop after this many pairs")
    s.add_argument("--json", action="store_true", help="one JSON line per pair on stdout")
    s.set_defaults(run=cmd_stream)

    s = sub.add_parser("adapt", help="re-adapt to a new camera layout (admin)")
    s.add_argument("--layout", help="the new layout's name (default: the registered one)")
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument("--pairs", help="a folder (view1/, view2/) or .tar/.zip of pairs")
    src.add_argument("--recent", dest="source", action="store_const", const="recent",
                     help="the recently kept request pairs")
    src.add_argument("--dataset", help="a data set under the service's data folder")
    s.add_argument("--settings", help="adapt options as JSON text, e.g. '{\"epochs\": 1}'")
    s.add_argument("--no-activate", action="store_true", help="keep serving the old bundle when it is done")
    s.add_argument("--wait", action="store_true", help="follow the job with a progress bar until it has ended and, "
                   "when done, its bundle is activated (or failed to be)")
    s.add_argument("--wait-timeout", dest="timeout", type=float, default=3600.0)
    s.add_argument("--poll", type=float, default=1.0, help="seconds between progress polls")
    s.add_argument("--json", action="store_true")
    s.set_defaults(run=cmd_adapt)

    s = sub.add_parser("bundles", help="list bundles; upload, download, activate, roll back, delete (admin)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--activate", metavar="ID"), g.add_argument("--rollback", action="store_true")
    g.add_argument("--delete", metavar="ID"), g.add_argument("--upload", metavar="ARCHIVE")
    g.add_argument("--download", metavar="ID")
    s.add_argument("--and-activate", action="store_true", help="with --upload: serve it once stored")
    s.add_argument("--out", help="with --download: a file or folder (default: here)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(run=cmd_bundles)

    s = sub.add_parser("layout", help="the registered layout and its alarm; --set registers one (admin)")
    s.add_argument("--set", metavar="NAME"), s.add_argument("--intrinsics", metavar="FILE.json")
    s.add_argument("--json", action="store_true")
    s.set_defaults(run=cmd_layout)

    s = sub.add_parser("status", help="health, the active bundle, the alarm, recent jobs")
    s.set_defaults(run=cmd_status)
    return p


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    """Run one command; the exit code (see the module doc). Errors: one line on stderr."""
    out = out or sys.stdout
    a = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        with Client(a.url, a.token, timeout=a.http_timeout) as c:
            return a.run(c, a, out)
    except E.Unreachable as exc:
        err.write(f"error: {exc}\n  is the service running? start it with `python -m service`, or pass --url "
                  f"(or set S2DHAND_URL)\n")
        return EXIT_UNREACHABLE
    except E.AuthError as exc:
        hint = {"unauthorized": "this command needs the admin token: --token or S2DHAND_ADMIN_TOKEN",
                "forbidden": "the admin token is wrong: check --token / S2DHAND_ADMIN_TOKEN",
                "admin_disabled": "the service was started without S2DHAND_ADMIN_TOKEN; set it there"}.get(exc.code, "")
        err.write(f"error: {exc}\n  {hint}\n")
        return EXIT_AUTH
    except E.Unavailable as exc:
        wait = f" (retry after {exc.retry_after_s:g} s)" if exc.retry_after_s is not None else ""
        err.write(f"error: service unavailable: {exc}{wait}\n")
        return EXIT_UNAVAILABLE
    except E.ServiceError as exc:
        err.write(f"error: the service refused the request: {exc}\n")
        return EXIT_REFUSED
    except E.LocalInputError as exc:
        err.write(f"error: {exc}\n")
        return EXIT_USAGE
    except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
        err.write(f"error: {exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        err.write("\ninterrupted\n")
        return 130
