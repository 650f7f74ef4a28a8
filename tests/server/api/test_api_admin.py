"""Admin: dashboard numbers, queueing a round, promote/rollback of the published alias."""

from __future__ import annotations

from api_helpers import ADMIN, client_auth

ADMIN_AUTH = {"Authorization": f"Bearer {ADMIN}"}


def test_dashboard_counts_the_pool(client, jpeg, png, publish):
    publish()
    for data, kind in ((jpeg, "image/jpeg"), (png, "image/png")):
        client.post("/v1/scenes/lab/images", content=data, headers={**client_auth(), "Content-Type": kind})
    r = client.get("/v1/admin/dashboard", headers=ADMIN_AUTH)
    assert r.status_code == 200, r.text
    body = r.json()
    (scene,) = body["scenes"]
    assert scene["scene"] == "lab" and scene["pool"] == {"pending": 2, "labelled": 0, "rejected": 0}
    assert scene["published_version"] == 1 and [v["version"] for v in scene["versions"]] == [1]
    assert scene["teacher"]["labelled"] == 0 and scene["teacher"]["acceptance_rate"] is None
    assert body["jobs"] == {"label:queued": 2}
    assert body["storage_bytes"]["images"] == len(jpeg) + len(png) and body["storage_bytes"]["models"] > 0


def test_round_request_is_queued_once(client):
    first = client.post("/v1/admin/rounds", json={"scene": "lab"}, headers=ADMIN_AUTH)
    again = client.post("/v1/admin/rounds", json={"scene": "lab"}, headers=ADMIN_AUTH)
    assert first.status_code == again.status_code == 202
    assert again.json()["job_id"] == first.json()["job_id"] and again.json()["duplicate"] is True
    assert client.post("/v1/admin/rounds", json={"scene": "nowhere"}, headers=ADMIN_AUTH).status_code == 404
    r = client.post("/v1/admin/rounds", json={}, headers=ADMIN_AUTH)
    assert r.status_code == 422 and r.json()["error"] == "invalid_request"


def test_promote_rolls_latest_back_and_forward(client, publish):
    publish()
    publish(parent=1)
    assert client.get("/v1/scenes/lab/models/latest", headers=client_auth()).json()["version"] == 2
    r = client.post("/v1/admin/scenes/lab/models/1/promote", headers=ADMIN_AUTH)
    assert r.status_code == 200 and r.json()["version"] == 1
    assert client.get("/v1/scenes/lab/models/latest", headers=client_auth()).json()["version"] == 1
    assert client.post("/v1/admin/scenes/lab/models/9/promote", headers=ADMIN_AUTH).status_code == 404
    publish(parent=1)  # a new publish moves the alias forward again, with a higher number
    assert client.get("/v1/scenes/lab/models/latest", headers=client_auth()).json()["version"] == 3


def _fail_a_label_job(db, client, jpeg) -> int:
    from server.store import jobs

    client.post("/v1/scenes/lab/images", content=jpeg, headers={**client_auth(), "Content-Type": "image/jpeg"})
    with db.session() as s:
        (job,) = jobs.claim(s, "label", "w", lease_s=60, max_attempts=1)
        jobs.start(s, job.id, "w", lease_s=60)
        jobs.release(s, job.id, "w", "ValueError: boom", max_attempts=1)
    return job.id


def test_dashboard_lists_failed_jobs_with_their_reason(client, db, jpeg):
    job_id = _fail_a_label_job(db, client, jpeg)
    body = client.get("/v1/admin/dashboard", headers=ADMIN_AUTH).json()
    (failed,) = body["failed_jobs"]
    assert failed["id"] == job_id and failed["state"] == "failed" and failed["error"] == "ValueError: boom"
    assert body["stuck_jobs"] == []


def test_a_job_id_past_the_database_integer_is_422_not_500(client):
    """Found by the longer fuzz run (CONDO_FUZZ_EXAMPLES=300): SQLite cannot bind 2**69 (OverflowError)."""
    r = client.post("/v1/admin/jobs/546454466316407341056/retry", headers=ADMIN_AUTH)
    assert r.status_code == 422 and r.json()["error"] == "invalid_request", r.text
    r = client.post(f"/v1/admin/scenes/lab/models/{2**63}/promote", headers=ADMIN_AUTH)
    assert r.status_code == 422 and r.json()["error"] == "invalid_request", r.text


def test_retry_requeues_a_failed_job(client, db, jpeg):
    job_id = _fail_a_label_job(db, client, jpeg)
    r = client.post(f"/v1/admin/jobs/{job_id}/retry", headers=ADMIN_AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "queued" and r.json()["attempts"] == 0
    again = client.post(f"/v1/admin/jobs/{job_id}/retry", headers=ADMIN_AUTH)  # queued now, not failed
    assert again.status_code == 409 and again.json()["error"] == "job_not_failed"
    missing = client.post("/v1/admin/jobs/999/retry", headers=ADMIN_AUTH)
    assert missing.status_code == 404 and missing.json()["error"] == "unknown_job"
    assert client.post(f"/v1/admin/jobs/{job_id}/retry", headers=client_auth()).status_code in (401, 403)
