"""The publish gate: a round whose validation error regressed beyond the tolerance is recorded, with its
numbers, and not published; `latest` stays where it was."""

from __future__ import annotations

from fastapi.testclient import TestClient
from sqlalchemy import select
from worker_helpers import ADMIN, CLIENT, wait_for

from server.api.app import create_app
from server.core.config import Settings
from server.core.db import Database
from server.data.scans import load_dataset
from server.store import registry
from server.store.tables import Image, Round
from server.worker import Worker


def test_regressed_round_is_recorded_not_published(data_dir, smoke_dataset):
    # a negative slack makes any round a regression: the gate must refuse it
    settings = Settings(data_dir=data_dir, client_tokens=CLIENT, admin_token=ADMIN, auto_rounds=False,
                        publish_tolerance=0.0, publish_slack_m=-1000.0, _env_file=None)
    frames = load_dataset(smoke_dataset).by_role("inference")[0].frames[:12]
    db = Database(settings.db_url)
    worker = Worker(settings)

    def labelled():
        worker.step()
        with db.session() as s:
            return s.scalar(select(Image.id).where(Image.status == "pending").limit(1)) is None

    def finished():
        worker.step()
        with db.session() as s:
            return s.scalar(select(Round).where(Round.state != "running"))

    with TestClient(create_app(settings)) as http:
        for f in frames:
            http.post("/v1/scenes/smoke/images", content=f.image_path.read_bytes(),
                      headers={"Authorization": f"Bearer {CLIENT}", "Content-Type": "image/png"})
        wait_for(labelled, 120, "labels")
        assert http.post("/v1/admin/rounds", json={"scene": "smoke"},
                         headers={"Authorization": f"Bearer {ADMIN}"}).status_code == 202
    round_row = wait_for(finished, 240, "the round")
    assert round_row.state == "not_published" and not round_row.published and round_row.version is None
    assert "regressed" in round_row.reason
    assert round_row.val_before["n"] > 0 and round_row.val_after["n"] > 0 and round_row.iterations > 0
    with db.session() as s:
        assert registry.latest(s, "smoke").version == 1
        assert [v.version for v in registry.versions(s, "smoke")] == [1]
        assert s.scalar(select(Image.round_id).limit(1)) == round_row.id  # its labels count as used
    db.dispose()
