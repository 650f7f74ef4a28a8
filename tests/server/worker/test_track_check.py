"""The rounds' track check (`server.store.tracks.track_check`, scene conf ``track``): when a round freezes its
new images, a label off the path of the same client's other labels is rejected, a label whose window still
has an upload waiting for the teacher is held for a later round, and uploads without a client id or a
capture time are judged as before. Real uploads through the app into real SQLite."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from worker_helpers import ADMIN, CLIENT

from server.api.app import create_app
from server.core.config import Settings
from server.core.db import Database
from server.data.scans import load_dataset
from server.store import rounds
from server.store.tables import DONE, LABEL_JOB, LABELLED, REJECTED, Image, Job, Label, Scene
from server.teacher.track import REASON

START = dt.datetime(2026, 12, 22, 9, 0, tzinfo=dt.UTC)
WRONG = 6  # the frame whose label is 0.5 m off
REJECT_ONLY = {"complete": False}  # the check as candidate D: off-track labels rejected, none corrected


def _upload(settings: Settings, frames, client: str | None, first: int = 0) -> list[int]:
    """Each frame's bytes, as one client capturing a frame every 0.5 s from frame ``first`` on (None: no
    metadata); image ids."""
    ids = []
    with TestClient(create_app(settings)) as http:
        for k, f in enumerate(frames, start=first):
            meta = {} if client is None else {
                "client_id": client, "captured_at": (START + dt.timedelta(seconds=0.5 * k)).isoformat()}
            r = http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                          headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/png",
                                   "X-Condo-Metadata": json.dumps(meta)})
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
    return ids


def _label(db: Database, ids: list[int], frames, skip: tuple[int, ...] = (), first: int = 0,
           wrong: tuple[int, ...] = (WRONG,)) -> None:
    """What the teacher would write: the ground-truth pose, the ``wrong`` frames' moved 0.5 m sideways
    (frames numbered from ``first``)."""
    with db.write() as s:
        for k, (image_id, f) in enumerate(zip(ids, frames, strict=True), start=first):
            if k in skip:
                continue
            t = f.pose.t + (np.array([0.0, 0.5, 0.0]) if k in wrong else 0.0)
            s.add(Label(image_id=image_id, accepted=True, t=t.tolist(), q=f.pose.q.tolist()))
            s.get(Image, image_id).status = LABELLED
            for job in s.scalars(select(Job).where(Job.kind == LABEL_JOB, Job.image_id == image_id)):
                job.state = DONE


def _freeze_with(db: Database, conf: dict, extent: float):
    """A round job frozen with the track check ``conf``: ((its new image ids, its round id), the job's params)."""
    with db.write() as s:
        job = Job(kind="round", scene="smoke")
        s.add(job)
        s.flush()
        row = rounds.freeze(s, job, base_version=1, capacity=None, track=(conf, extent))
        job = s.get(Job, job.id)
        job.state = DONE  # as if trained: the scene may open its next round
        return (list(row.image_ids), row.id) if row else ([], None), dict(job.params or {})


def _freeze(db: Database, extent_m: float):
    (ids, _), params = _freeze_with(db, REJECT_ONLY, extent_m)
    return ids, params


def _setting(data_dir, smoke_dataset):
    settings = Settings(data_dir=data_dir, client_tokens=CLIENT, admin_token=ADMIN, auto_rounds=False,
                        _env_file=None)
    dataset = load_dataset(smoke_dataset)
    frames = dataset.by_role("inference")[0].frames[:13]
    return settings, Database(settings.db_url), frames, dataset.scene_extent_m["smoke"]


def test_a_label_off_its_clients_path_is_rejected_when_the_round_freezes(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames)
    frozen, params = _freeze(db, extent)
    assert frozen == [i for k, i in enumerate(ids) if k != WRONG]
    assert params["track_rejected"] == 1
    with db.session() as s:
        assert s.get(Image, ids[WRONG]).status == REJECTED
        label = s.get(Label, ids[WRONG])
        assert label.accepted is False and label.reason.startswith(REASON)


def test_a_label_waits_while_a_neighbour_of_its_client_is_still_with_the_teacher(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames, skip=(7,))  # frame 7's label job is still queued
    frozen, params = _freeze(db, extent)
    waiting = {k for k in range(len(frames)) if k != 7 and abs(k - 7) * 0.5 <= 4.0}  # within its 4 s window
    assert frozen == [i for k, i in enumerate(ids) if k not in waiting | {7}]
    assert params["track_held"] == len(waiting)
    _label(db, ids, frames, skip=tuple(k for k in range(len(frames)) if k != 7))
    frozen, _ = _freeze(db, extent)  # the next round judges them, now with frame 7 as a neighbour
    assert frozen == [i for k, i in enumerate(ids) if k in waiting | {7} and k != WRONG]


def test_uploads_without_a_client_or_a_capture_time_are_not_judged(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, None)
    _label(db, ids, frames)
    frozen, params = _freeze(db, extent)
    assert frozen == ids
    assert params["track_rejected"] == 0


@pytest.mark.parametrize("track", [REJECT_ONLY, None])
def test_the_worker_runs_the_check_only_for_a_scene_set_up_with_it(data_dir, smoke_dataset, track):
    from server.bootstrap import register_scene
    from server.store import jobs
    from server.worker import Worker
    from server.worker.rounds import freeze

    settings, db, frames, _ = _setting(data_dir, smoke_dataset)
    register_scene(db, "smoke", smoke_dataset, teacher_kind="hloc", map_path=None, arch="posenet",
                   conf={"data_scene": "smoke"} | ({"track": track} if track is not None else {}), settings=settings)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames)
    worker = Worker(settings, db)
    with db.write() as s:
        rounds.queue(s, "smoke", "admin")
    with db.session() as s:
        job = jobs.claim(s, "round", worker.id, 60)[0]
        assert jobs.start(s, job.id, worker.id, 60)
    row = freeze(worker, job)  # server.worker.rounds: the scene's conf decides
    assert (ids[WRONG] in row.image_ids) is (track is None)


def test_init_scene_with_track_stores_the_check_in_the_scene_conf(data_dir, smoke_dataset):
    from server.bootstrap import init_scene

    settings, db, _, _ = _setting(data_dir, smoke_dataset)
    init_scene(settings, db, "tracked", smoke_dataset,
               {"teacher": "gt", "teacher_conf": {"allow_ground_truth": True}, "track": {"window_s": 2.0},
                "train_conf": {"max_iters": 2, "backbone": "small"}})
    with db.session() as s:
        assert s.get(Scene, "tracked").conf["track"] == {"window_s": 2.0}
        assert "track" not in (s.get(Scene, "smoke").conf or {})  # off unless asked for


def test_an_upload_whose_label_job_failed_for_good_is_not_waited_for(data_dir, smoke_dataset):
    from server.store.tables import FAILED

    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames, skip=(7,))
    with db.write() as s:
        for job in s.scalars(select(Job).where(Job.kind == LABEL_JOB, Job.image_id == ids[7])):
            job.state = FAILED  # used up its attempts: its image stays pending, with no teacher coming
    frozen, params = _freeze(db, extent)
    assert params["track_held"] == 0
    assert frozen == [i for k, i in enumerate(ids) if k not in (7, WRONG)]


def test_held_labels_do_not_count_towards_an_automatic_round(data_dir, smoke_dataset):
    from server.bootstrap import register_scene
    from server.worker import Worker

    settings, db, frames, _ = _setting(data_dir, smoke_dataset)
    settings = settings.model_copy(update={"round_min_new": 5})
    register_scene(db, "smoke", smoke_dataset, teacher_kind="hloc", map_path=None, arch="posenet",
                   conf={"data_scene": "smoke", "track": {}}, settings=settings)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames, skip=(7,))  # 12 new labels, every one within 4 s of frame 7, still queued
    worker = Worker(settings, db)
    assert worker.queue_rounds() == 0  # a round now would freeze none of them
    _label(db, ids, frames, skip=tuple(k for k in range(len(frames)) if k != 7))
    assert worker.queue_rounds() == 1


def _reject(db: Database, image_id: int, reason: str) -> None:
    """What the teacher writes for a frame its frame gate refused."""
    with db.write() as s:
        s.merge(Label(image_id=image_id, accepted=False, reason=reason))
        s.get(Image, image_id).status = REJECTED
        for job in s.scalars(select(Job).where(Job.kind == LABEL_JOB, Job.image_id == image_id)):
            job.state = DONE


def test_with_complete_the_track_corrects_a_near_miss_and_fills_a_frame_the_gate_refused(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames, skip=(3, 9))
    _reject(db, ids[3], "too_few_inliers: 12")  # the path knows where the camera was
    _reject(db, ids[9], "too_few_features: 4")  # a blank image gets no pose
    (frozen, _), params = _freeze_with(db, {"complete": True}, extent)
    assert frozen == [i for k, i in enumerate(ids) if k != 9]  # the near miss stays, corrected; 3 joins
    assert (params["track_corrected"], params["track_filled"], params["track_rejected"]) == (1, 1, 0)
    with db.session() as s:
        for k, reason in ((WRONG, "track_corrected"), (3, "track_filled")):
            label = s.get(Label, ids[k])
            assert label.accepted and label.reason.startswith(reason)
            assert np.linalg.norm(np.array(label.t) - frames[k].pose.t) < 0.1  # back on the path
        assert s.get(Image, ids[3]).status == LABELLED and s.get(Image, ids[9]).status == REJECTED



def test_with_complete_a_label_an_earlier_round_used_is_never_changed(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    first = _upload(settings, frames[:7], "phone-1")
    _label(db, first, frames[:7], wrong=())
    (frozen, round_1), _ = _freeze_with(db, {}, extent)
    assert frozen == first
    with db.write() as s:  # as if round 1 had learnt a near miss at frame 3
        s.get(Label, first[3]).t = (frames[3].pose.t + [0.0, 0.5, 0.0]).tolist()
    before = list(np.array(frames[3].pose.t) + [0.0, 0.5, 0.0])
    later = _upload(settings, frames[7:], "phone-1", first=7)
    _label(db, later, frames[7:], first=7, wrong=(9,))
    (frozen, _), params = _freeze_with(db, {}, extent)
    assert frozen == later and params["track_corrected"] >= 1
    with db.session() as s:
        assert np.allclose(s.get(Label, first[3]).t, before) and s.get(Image, first[3]).round_id == round_1
        label = s.get(Label, later[2])  # frame 9, put back on the path (which frame 3 is not on)
        assert label.reason.startswith("track_corrected") and np.linalg.norm(np.array(label.t) - frames[9].pose.t) < 0.1


def test_with_complete_a_refused_frame_waits_while_a_neighbour_is_still_with_the_teacher(data_dir, smoke_dataset):
    settings, db, frames, extent = _setting(data_dir, smoke_dataset)
    ids = _upload(settings, frames, "phone-1")
    _label(db, ids, frames, skip=(3, 10), wrong=())
    _reject(db, ids[3], "too_few_inliers: 12")  # frame 10 is still queued, 3.5 s after frame 3
    (frozen, _), params = _freeze_with(db, {}, extent)
    assert ids[3] not in frozen and params["track_filled"] == 0  # held labels around 10; 3 waits with them
    _label(db, ids, frames, skip=tuple(k for k in range(len(frames)) if k != 10), wrong=())
    (frozen, _), params = _freeze_with(db, {}, extent)
    assert ids[3] in frozen and params["track_filled"] == 1
    with db.session() as s:
        label = s.get(Label, ids[3])
        assert np.linalg.norm(np.array(label.t) - frames[3].pose.t) < 0.1
        assert abs(np.dot(label.q, frames[3].pose.q)) > np.cos(np.radians(1.0) / 2)  # within a degree
