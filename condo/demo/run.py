"""The whole continual loop on one machine: synthetic scene -> server + worker -> clients -> rounds -> report.

Layout of a demo directory (kept at the end for inspection):

    <dir>/dataset/            the synthetic scans (`condo synth`), reused by a rerun with the same preset/seed
    <dir>/server/             CONDO_DATA_DIR: condo.db, blobs/, models/<scene>/v<n>/, scenes/, work/
    <dir>/clients/client-<i>/ each simulated client's model cache and upload queue
    <dir>/logs/               serve.log, worker.log
    <dir>/report/             index.html, errors.png, trajectories.png, summary.json, dashboard.json

Rounds are asked for through `POST /v1/admin/rounds` once the teacher has seen the whole revealed scan
(CONDO_AUTO_ROUNDS=false): the automatic trigger counts labels and cannot know where a scan ends, so with
a threshold below the scan's accepted count a round would start mid-scan and the rest of the scan would
spill into the next round. One round per revealed scan, as in the paper.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from condo.demo.fleet import Fleet, uploads_check
from condo.demo.fleet import default_conf as fleet_defaults
from condo.demo.services import ServiceError, Services, wait_for
from condo.progress import Steps

logger = logging.getLogger(__name__)


default_conf: dict[str, Any] = {
    "preset": "demo",  # server.data.synth preset: 2 training scans + heavy snow + night, x 192 frames
    "arch": "posenet",
    # Train-only (version 1), trained to convergence: the cosine schedule ends at max_iters (the demo's cap,
    # below server.training.MAX_ITERS because the scene is small), early stopping on the validation split
    # may end it sooner. 1 thread: the demo's own processes share the cores (docs/demo.md)
    "train": {"max_iters": 1200, "batch_size": 16, "eval_every": 100, "patience": 5, "threads": 1,
              "backbone": "resnet-lean"},
    # CONDO_ROUND_CONF: the round's budget is N * b * budget_multiplier / batch iterations (the paper's rule);
    # lr 1e-4, not the rounds' 3e-4: from a converged model 3e-4 doubled the training scans' validation error
    "round": {"budget_multiplier": 1.0, "lr": 1e-4, "threads": 1},
    # CONDO_* settings of serve and worker; 1 round process: 2 (CONDO_ROUND_PROCESSES) measured slower here
    "server": {"auto_rounds": "false", "poll_s": 0.2, "label_batch": 8, "round_processes": 1,
               "publish_tolerance": 0.50, "publish_slack_m": 0.25, "publish_slack_deg": 15.0},
    "fleet": fleet_defaults,
    "reveal": None,  # how many inference scans the clients reveal, in the preset's order; None: all
    "timeouts": {"ready_s": 120.0, "label_s": 300.0, "round_s": 900.0, "update_s": 120.0},
}

QUICK: dict[str, Any] = {
    "preset": "smoke",  # 2 training scans + summer over-exposed + a short night scan, x 64 frames
    # 500 iterations: not converged, so the round keeps the rounds' own lr 3e-4; 250 were knife-edge (on an
    # AVX-512 VM the seed-0 round regressed validation 0.84 -> 2.16 m, seed 1's raised the inference error)
    "train": {"max_iters": 500, "backbone": "small"},  # its table was measured with `small`
    "round": {"lr": 3e-4},
    "reveal": 1,  # the summer scan only: one round
}


def merge(base: dict[str, Any], over: dict[str, Any] | None) -> dict[str, Any]:
    """Nested dict merge (over wins); unknown top-level keys are an error."""
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if k not in base:
            raise ValueError(f"unknown demo conf key {k!r}; known: {sorted(base)}")
        out[k] = {**out[k], **v} if isinstance(base[k], dict) and isinstance(v, dict) else v
    return out


class DemoError(RuntimeError):
    """The demo could not go on (a child died, a wait timed out, a check failed)."""


def prepare_dir(data_dir: Path, preset: str, seed: int) -> None:
    """A fresh demo directory, or one holding only a dataset of the same preset and seed (reused)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    leftovers = [p.name for p in data_dir.iterdir() if p.name != "dataset"]
    if leftovers:
        raise DemoError(f"{data_dir} already holds a demo run ({', '.join(sorted(leftovers))}); "
                        f"pass a new --data-dir (only a dataset/ of the same preset and seed is reused)")
    meta = data_dir / "dataset" / "condo.json"
    if meta.is_file():
        from server.data.synth import stale_render

        if (why := stale_render(preset, seed, json.loads(meta.read_text()))) is not None:
            raise DemoError(f"{data_dir / 'dataset'}: {why}; pass a new --data-dir")


def synthesize(steps: Steps, preset: str, out: Path, seed: int) -> Path:
    from server.data.synth import generate

    if (out / "condo.json").is_file():
        steps.info(f"reusing the dataset in {out}")
        return out
    partial = out.with_name(out.name + ".partial")
    import shutil

    shutil.rmtree(partial, ignore_errors=True)
    with steps.bar(f"synth {preset}") as update:
        generate(preset, partial, seed=seed, progress=lambda done, total: update(done, total))
    partial.rename(out)
    return out


def bootstrap(steps: Steps, conf: dict[str, Any], settings, dataset_dir: Path, scene: str, seed: int):
    """`condo db upgrade` + `condo scene init`: the teacher map and the Train-only model as version 1."""
    from server.bootstrap import init_scene
    from server.core.db import Database, current_revision, upgrade

    upgrade(settings.db_url)
    db = Database(settings.db_url)
    try:
        steps.info(f"database at revision {current_revision(db.engine)} ({settings.db_url})")
        train_conf = {**conf["train"], "seed": seed, "split_seed": seed}
        with steps.bar(f"map + Train-only {conf['arch']} ({train_conf['max_iters']} iterations at most)",
                       train_conf["max_iters"]) as update:
            row = init_scene(settings, db, scene, dataset_dir,
                             {"arch": conf["arch"], "teacher": "hloc", "train_conf": train_conf},
                             progress=lambda done, total, info=None: update(done, total, info))
        # the split the scene was set up with (recorded in the manifest and on the scene row): the demo
        # reveals and evaluates by the same one the worker trains and gates by
        return {"version": row.version, "sha256": row.sha256, "split_seed": row.manifest.get("split_seed", 0)}
    finally:
        db.dispose()


def _finished_rounds(scene_dashboard: dict[str, Any]) -> list[dict[str, Any]]:
    return sorted((r for r in scene_dashboard["rounds"] if r["state"] != "running"), key=lambda r: r["id"])


def reveal_scans(steps: Steps, conf: dict[str, Any], services: Services, fleet: Fleet, dataset,
                 scene: str, split_seed: int) -> list[dict[str, Any]]:
    """One inference scan at a time: clients localize + upload, teacher labels, one round, clients update."""
    from server.data.scans import split

    parts = split(dataset, seed=split_seed)
    scans = dataset.by_role("inference")[:conf["reveal"]]
    return [reveal_scan(steps, conf, services, fleet, scene, k, scan, parts) for k, scan in enumerate(scans, start=1)]


def reveal_scan(steps: Steps, conf: dict[str, Any], services: Services, fleet: Fleet, scene: str, k: int,
                scan, parts) -> dict[str, Any]:
    timeouts = conf["timeouts"]
    learn, held = parts.revealed_of(scan.name), parts.heldout_of(scan.name)
    steps.info(f"[bold]scan {k}: {scan.name}[/] ({scan.description or scan.role}): "
               f"{len(learn)} learnable frames to {len(fleet.clients)} clients, {len(held)} held out")
    with steps.bar(f"clients localize + upload {scan.name}", len(learn)) as update:
        seen = fleet.reveal(learn, progress=lambda d, n: update(d, n))
    if not seen["delivered"]:
        raise DemoError(f"the clients could not deliver {scan.name}'s uploads in time")
    steps.info(f"  clients ran v{seen['versions']}: median position error {seen['client_median_m']:.2f} m "
               f"on the frames they localized")
    expected = len(fleet.uploaded_sha256)

    with steps.bar(f"teacher labels {scan.name}", expected) as update:
        def labelled() -> dict[str, Any] | None:
            d = services.scene_dashboard(scene)
            looked = d["pool"].get("labelled", 0) + d["pool"].get("rejected", 0)
            update(looked, expected)
            return d if looked >= expected and d["pool"].get("pending", 0) == 0 else None

        d = wait_for(labelled, timeouts["label_s"], f"the teacher to label {scan.name}", interval=0.3,
                     alive=services.check_alive)
    steps.info(f"  teacher: {d['teacher']['accepted']} accepted / {d['teacher']['labelled']} looked at "
               f"so far; {d['unused_labels']} new labels for the round")
    if d["unused_labels"] == 0:  # the worker would skip the round job without a round row
        steps.info(f"  [bold yellow]no round[/]: the teacher accepted none of {scan.name}'s frames")
        return {"id": None, "scan": scan.name, "state": "skipped", "num_new": 0, "num_pool": None,
                "iterations": 0, "version": None, "reason": "the teacher accepted no frame of the scan",
                "seconds": 0.0, "client_median_m": seen["client_median_m"]}
    before = len(_finished_rounds(d))
    queued = services.queue_round(scene)
    started = time.monotonic()

    def finished() -> dict[str, Any] | None:
        done = _finished_rounds(services.scene_dashboard(scene))
        return done[-1] if len(done) > before else None

    with steps.status(f"round {k} ({scan.name}) training in the worker ...") as status:
        def tick() -> None:
            services.check_alive()
            if status is not None:
                workers = services.dashboard()["workers"]
                state = workers[0]["state"] if workers else "?"
                status.update(f"round {k} ({scan.name}): worker {state} [{time.monotonic() - started:.0f} s]")

        r = wait_for(finished, timeouts["round_s"], f"round {k} to finish", interval=0.5, alive=tick)
    r = {**r, "scan": scan.name, "job_id": queued["job_id"], "seconds": round(time.monotonic() - started, 1),
         "client_median_m": seen["client_median_m"]}
    if r["state"] != "published":
        steps.info(f"  round {r['id']}: [bold yellow]{r['state']}[/] ({r['reason']})")
        return r
    steps.info(f"  round {r['id']}: {r['iterations']} iterations on {r['num_new']} new + {r['num_pool']} pool "
               f"images in {r['seconds']:.0f} s -> [bold green]published v{r['version']}[/] ({r['reason']})")
    t = time.monotonic()
    if not fleet.wait_for_version(r["version"], timeouts["update_s"]):
        raise DemoError(f"clients still run {fleet.versions()} {timeouts['update_s']:.0f} s after "
                        f"v{r['version']} was published")
    steps.info(f"  all {len(fleet.clients)} clients hot-swapped to v{r['version']} in {time.monotonic() - t:.1f} s")
    return r


def run_demo(data_dir: Path, quick: bool = False, seed: int = 0, conf: dict[str, Any] | None = None,
             console=None, quiet: bool = False) -> dict[str, Any]:
    """Run the demo into ``data_dir``; returns the summary (also written to report/summary.json)."""
    from condo.demo import report
    from server.core.config import Settings
    from server.data.scans import load_dataset

    conf = merge(merge(default_conf, QUICK) if quick else default_conf, conf)
    if console is None:
        from condo.progress import console
    steps = Steps(console, quiet)
    started, seconds = time.monotonic(), {}
    data_dir = Path(data_dir).resolve()
    prepare_dir(data_dir, conf["preset"], seed)

    steps.step(f"synthetic scene ({conf['preset']}, seed {seed})")
    t = time.monotonic()
    dataset_dir = synthesize(steps, conf["preset"], data_dir / "dataset", seed)
    dataset = load_dataset(dataset_dir)
    scene = dataset.scenes[0]
    steps.info(f"{len(dataset.scans)} scans: " + ", ".join(f"{s.name} ({s.role}, {len(s.frames)} frames)"
                                                         for s in dataset.scans))
    seconds["synth"] = time.monotonic() - t

    server_dir = data_dir / "server"
    server_settings = {**conf["server"], "round_conf": json.dumps(conf["round"])}
    settings = Settings(data_dir=server_dir, **{k: v for k, v in server_settings.items() if k != "round_conf"},
                        round_conf=conf["round"])
    steps.step(f"database + scene {scene!r} (teacher map, Train-only model = version 1)")
    t = time.monotonic()
    v1 = bootstrap(steps, conf, settings, dataset_dir, scene, seed)
    steps.info(f"published version {v1['version']} (sha256 {v1['sha256'][:12]}..)")
    seconds["bootstrap"] = time.monotonic() - t

    steps.step("condo serve + condo worker on loopback")
    t = time.monotonic()
    services = Services(server_dir, data_dir / "logs", server_settings)
    fleet = None
    try:
        services.start(conf["timeouts"]["ready_s"])
        steps.info(f"serving {services.url} (pids serve {services.procs['serve'].pid}, worker "
                   f"{services.procs['worker'].pid}); logs in {services.log_dir}")
        seconds["start"] = time.monotonic() - t

        steps.step(f"{conf['fleet']['clients']} clients reveal the inference scans; one round per scan")
        t = time.monotonic()
        from shared import signing  # the clients trust the key bootstrap signed v1 with, read offline

        public_key = signing.public_key_text(signing.load_private_key(settings.signing_key_path))
        fleet = Fleet(services.url, scene, services.client_token, data_dir / "clients",
                      {**conf["fleet"], "signing_key": public_key})
        if not fleet.wait_for_version(1, conf["fleet"]["ready_timeout_s"]):
            raise DemoError(f"the clients got no model in {conf['fleet']['ready_timeout_s']:.0f} s")
        steps.info(f"{len(fleet.clients)} clients running v1 ({fleet.clients[0].backend})")
        rounds = reveal_scans(steps, conf, services, fleet, dataset, scene, v1["split_seed"])
        counts = fleet.upload_counts()
        sha256s = set(fleet.uploaded_sha256)
        fleet.close()
        fleet = None
        seconds["rounds"] = time.monotonic() - t

        dashboard = services.dashboard()
    finally:
        if fleet is not None:
            fleet.close()
        codes = services.stop()
    scene_dash = next(d for d in dashboard["scenes"] if d["scene"] == scene)

    steps.step("held-out evaluation of every published version + report")
    t = time.monotonic()
    from server.store.registry import checkpoint_dir  # noqa: F401  (layout documented in docs/server.md)

    checkpoints = {v["version"]: server_dir / "models" / scene / f"v{v['version']}" for v in scene_dash["versions"]}
    evaluations = report.evaluate_versions(dataset, checkpoints, v1["split_seed"])
    rows = report.table_rows(evaluations)
    uploads = uploads_check(counts, sha256s, settings.db_url, scene, scene_dash)
    report_dir = data_dir / "report"
    report_dir.mkdir(parents=True, exist_ok=True)
    plots = [report.plot_errors(rows, report_dir / "errors.png").name,
             report.plot_trajectories(dataset, evaluations, report_dir / "trajectories.png",
                                     v1["split_seed"]).name]
    seconds["report"] = time.monotonic() - t
    first, last = rows[0], rows[-1]
    summary: dict[str, Any] = {
        "data_dir": str(data_dir), "preset": conf["preset"], "scene": scene, "seed": seed, "quick": quick,
        "clients": conf["fleet"]["clients"], "versions": [r["version"] for r in rows],
        "table": rows, "rounds": [{k: r.get(k) for k in ("id", "scan", "state", "num_new", "num_pool", "iterations",
                                                          "budget_b", "version", "reason", "val_before", "val_after",
                                                          "seconds", "client_median_m")} for r in rounds],
        "inference_median_m": {"first": first["inference"]["median_m"], "last": last["inference"]["median_m"]},
        "improved": len(rows) > 1 and last["inference"]["median_m"] < first["inference"]["median_m"],
        "outcome": report.outcome(rows, rounds),
        "uploads": uploads, "exit_codes": codes, "dashboard": dashboard, "plots": plots,
        "report": str(report_dir / "index.html"), "conf": conf,
    }
    seconds["steps"] = {k: round(v, 1) for k, v in seconds.items()}
    summary["seconds"] = {**seconds["steps"], "total": round(time.monotonic() - started, 1)}
    report.write_html(summary, report_dir)
    (report_dir / "dashboard.json").write_text(json.dumps(dashboard, indent=2))
    (report_dir / "summary.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "dashboard"},
                                                         indent=2, default=_json_default))

    steps.step("shut down")
    steps.info(f"serve exited {codes.get('serve')}, worker exited {codes.get('worker')}; clients closed")
    if not quiet:
        report.print_table(rows, console)
        console.print(f"uploads: {uploads['accepted']} answered 201, {uploads['pool']} in the pool, "
                      f"missing {uploads['missing']}")
        console.print(f"inference median {first['inference']['median_m']:.2f} m (v1) -> "
                      f"{last['inference']['median_m']:.2f} m (v{last['version']})")
        o = summary["outcome"]
        console.print(f"domain gap before the first round: inference median {o['gap']:.1f}x the training median; "
                      f"every round published: {'yes' if o['every_round_published'] else 'no'}; "
                      f"inference median lower after every round: {'yes' if o['inference_falls'] else 'no'}")
        console.print(f"report: {summary['report']}")
        console.print(f"data directory (kept): [bold]{data_dir}[/]  ({summary['seconds']['total']:.0f} s)")
    return summary


def _json_default(x: Any) -> Any:
    if isinstance(x, float) and math.isnan(x):
        return None
    return str(x)


__all__ = ["DemoError", "QUICK", "ServiceError", "default_conf", "merge", "run_demo"]
