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
