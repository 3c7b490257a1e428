"""Per-photo work on workers (engine/workers.py, issue 36 item 4): in this process and on a local
2-CPU Ray instance, the same results, errors passed through, a cancel that stops the tasks, the
depth maps identical both ways, and the job's --workers / --cluster checked and kept out of the
stages' fingerprints."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from engine import workers
from engine.core import protocol
from engine.errors import CancelledRun, EngineError
from engine.mvs.maps import DepthMap
from engine.mvs.patchmatch import PatchMatchOptions
from engine.mvs.pipeline import DepthSettings, SetInputs, estimate_set
from engine.mvs.prior import PriorOptions
from engine.pool import Pool
from engine.workers import Workers
from tests.engine.conftest import INGEST, run_engine
from tests.engine.ray_tasks import crash, refused, squared
from tests.engine.test_depth import ARC, camera_at, render


@pytest.fixture
def ray_pool():
    """A local Ray instance of 2 CPUs (what --workers 2 starts), stopped after the test."""
    pool = Pool(Workers(2))
    yield pool
    workers.stop()


def test_tasks_in_this_process_run_in_order_with_its_threads_and_see_the_cancel():
    threads = torch.get_num_threads()
    done: list[tuple[int, int, int]] = []
    Pool(Workers()).run(
        squared,
        [(k, (np.array([k]),)) for k in (3, 1, 2)],
        lambda k, r: done.append((k, int(r[0][0]), r[1])),
        lambda: None,
    )
    assert done == [(3, 9, threads), (1, 1, threads), (2, 4, threads)]  # in order, with this process' threads

    def cancel():
        raise CancelledRun()

    with pytest.raises(CancelledRun):
        Pool(Workers()).run(squared, [(0, (np.array([1]),))], lambda k, r: done.append(k), cancel)
    assert len(done) == 3


def test_a_local_ray_instance_of_two_runs_tasks_side_by_side_with_the_same_results(ray_pool):
    shared = ray_pool.share(np.arange(4))  # put once, read by every task as the array itself
    ray_pool.run(squared, [(k, (shared, 0.5)) for k in range(2)], lambda k, r: None, lambda: None)  # both up
    done = {}
    started = time.monotonic()
    ray_pool.run(squared, [(k, (shared, 1.0)) for k in range(4)], lambda k, r: done.__setitem__(k, r), lambda: None)
    seconds = time.monotonic() - started
    assert sorted(done) == [0, 1, 2, 3]
    assert all(np.array_equal(r[0], np.arange(4) ** 2) for r in done.values())
    assert {r[1] for r in done.values()} == {1}  # one thread a task: the CPU Ray gave it
    assert len({r[2] for r in done.values()}) == 2 and os.getpid() not in {r[2] for r in done.values()}
    assert seconds < 3.5  # four 1 s tasks on two workers: two rounds, not four


def test_an_engine_error_in_a_ray_task_arrives_as_itself(ray_pool):
    with pytest.raises(EngineError) as raised:
        ray_pool.run(refused, [("a", ("/photos/a.jpg",))], lambda k, r: None, lambda: None)
    assert raised.value.code == "PHOTOS_NOT_FOUND"
    assert raised.value.message == "/photos/a.jpg is gone" and raised.value.hint == "put it back"


def test_a_worker_that_dies_is_worker_lost_and_the_instance_goes_on(ray_pool):
    with pytest.raises(EngineError) as lost:
        ray_pool.run(crash, [(7, (3,))], lambda k, r: None, lambda: None)
    assert lost.value.code == "WORKER_LOST"
    assert lost.value.message.startswith("a worker died while computing task 7 on 2 local Ray workers (")
    out = []
    ray_pool.run(squared, [(1, (np.full(1, 2.0),))], lambda k, r: out.append(r[0][0]), lambda: None)
    assert out == [4.0]


def test_a_cancel_stops_the_ray_tasks_still_running(ray_pool):
    ray_pool.run(squared, [(0, (np.ones(1),))], lambda k, r: None, lambda: None)  # the workers are up
    deadline = time.monotonic() + 1.0

    def cancel_after_a_second():
        if time.monotonic() > deadline:
            raise CancelledRun()

    done = []
    started = time.monotonic()
    with pytest.raises(CancelledRun):
        ray_pool.run(
            squared, [(k, (np.ones(1), 60.0)) for k in range(3)], lambda k, r: done.append(k), cancel_after_a_second
        )
    assert done == [] and time.monotonic() - started < 5.0  # not the 60 s the tasks would take
    out = []
    ray_pool.run(squared, [(9, (np.full(1, 3.0),))], lambda k, r: out.append(r[0][0]), lambda: None)
    assert out == [9.0]  # the instance still works after the cancel


def test_depth_maps_are_identical_in_this_process_and_on_two_ray_workers(tmp_path, ray_pool):
    cameras = [camera_at(c) for c in ARC[:4]]
    photos = [render(c, "plane")[0] for c in cameras]
    points = np.random.default_rng(0).uniform(-0.8, 0.8, (300, 3))
    points[:, 1] = 0.3 * points[:, 0] + 0.2 * points[:, 2]  # on the test scene's plane
    inputs = SetInputs([f"p{i}.png" for i in range(4)], photos, cameras, points)
    settings = DepthSettings(
        160, 3, PatchMatchOptions(levels=2, iterations=2), 0.5, 2, 1.0, 0.01, 0, PriorOptions(), 2, 0.2
    )
    records = {}
    for name, pool in (("here", Pool(Workers())), ("ray", ray_pool)):
        (tmp_path / name).mkdir()
        records[name] = estimate_set(
            inputs,
            settings,
            tmp_path / name,
            "cpu",
            report=lambda *a: None,
            check=lambda: None,
            warn=lambda *a: None,
            pool=pool,
        )
    assert [p.map for p in records["ray"]] == [p.map for p in records["here"]] and all(p.map for p in records["ray"])
    for entry in records["here"]:
        here, there = DepthMap.load(tmp_path / "here" / entry.map), DepthMap.load(tmp_path / "ray" / entry.map)
        assert here.valid_share > 0.5
        for a, b in ((here.depth, there.depth), (here.normal, there.normal), (here.confidence, there.confidence)):
            assert np.array_equal(a, b, equal_nan=True)  # bit for bit
    assert [p.prior_share for p in records["ray"]] == [p.prior_share for p in records["here"]]


def test_workers_are_checked_kept_in_the_job_and_out_of_the_fingerprints(tmp_path, photo_factory):
    photos = tmp_path / "photos"
    photo_factory(photos, 4)
    job = tmp_path / "job"
    bad = run_engine(*INGEST, "--job", str(job), "--photos", str(photos), "--workers", "0")
    assert bad.returncode == protocol.EXIT_FAILED
    assert bad.error.code == "JOB_INVALID" and bad.error.message == "--workers 0 is not a whole number from 1 to 512"
    spaced = run_engine(*INGEST, "--job", str(job), "--photos", str(photos), "--cluster", "head node:6379")
    assert (
        spaced.error.code == "JOB_INVALID" and "--cluster 'head node:6379' is not a Ray address" in spaced.error.message
    )
    first = run_engine(*INGEST, "--job", str(job), "--photos", str(photos))
    assert first.returncode == 0, first.stderr[-2000:]
    again = run_engine(*INGEST, "--job", str(job), "--workers", "2")
    assert again.returncode == 0, again.stderr[-2000:]
    assert [(s.name, s.state) for s in again.of_type(protocol.Stage)] == [("ingest", "skipped")]
    spec = json.loads((job / "job.json").read_text())["spec"]
    assert spec["workers"] == 2 and spec["cluster"] == ""


def test_asking_for_workers_without_ray_names_the_requirements_file(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an engine environment without Ray has
    workers.require_ray(Workers())  # one worker: Ray is not needed
    with pytest.raises(EngineError) as raised:
        workers.require_ray(Workers(3))
    assert raised.value.code == "ENGINE_ENV_INCOMPLETE"
    assert "running on 3 local Ray workers needs Ray" in raised.value.message
    assert f"{sys.executable} -m pip install -r {workers.REQUIREMENTS}" in raised.value.hint
    assert workers.REQUIREMENTS.is_file() and "ray==" in workers.REQUIREMENTS.read_text()


def test_a_cluster_address_runs_the_tasks_on_that_cluster(tmp_path):
    """``--cluster HOST:PORT``: a head node started by ``ray start --head`` (here on this machine) runs
    the tasks; an address nobody answers at is refused at once, not retried for minutes."""
    ray = str(Path(sys.executable).parent / "ray")
    port = "6391"
    head = [ray, "start", "--head", "--port", port, "--num-cpus", "2", "--include-dashboard=false"]
    started = subprocess.run(
        head, capture_output=True, text=True, timeout=120, env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    )
    assert started.returncode == 0, started.stderr[-2000:]
    try:
        pool = Pool(Workers(1, f"127.0.0.1:{port}"))
        assert pool.ray  # one worker asked for, but the cluster's
        done = {}
        pool.run(squared, [(k, (np.full(2, k),)) for k in range(3)], lambda k, r: done.__setitem__(k, r), lambda: None)
        assert {k: r[0].tolist() for k, r in done.items()} == {0: [0, 0], 1: [1, 1], 2: [4, 4]}
        assert os.getpid() not in {r[2] for r in done.values()}
    finally:
        workers.stop()
        subprocess.run([ray, "stop", "--force"], capture_output=True, timeout=120)
    started = time.monotonic()
    with pytest.raises(EngineError) as refused:
        Pool(Workers(1, f"127.0.0.1:{port}"))
    assert refused.value.code == "WORKERS_UNAVAILABLE" and time.monotonic() - started < 10
    assert refused.value.message.startswith(f"the Ray cluster at 127.0.0.1:{port} does not answer")


def test_a_depth_map_is_the_same_on_one_thread_and_on_two():
    """What makes the packages with and without Ray the same: a photo's map does not depend on the
    number of threads that made it (F.interpolate on the normals' 3 channels did: replaced)."""
    from engine.mvs.patchmatch import _bilinear
    from engine.mvs.pipeline import PhotoTask, raw_map_task

    cameras = [camera_at(c) for c in ARC[:3]]
    greys = [render(c, "plane")[0].mean(-1).astype(np.float32) / 255.0 for c in cameras]
    settings = DepthSettings(160, 2, PatchMatchOptions(levels=3, iterations=2), 0.5, 2, 1.0, 0.01, 0)
    photo = PhotoTask.of(0, ["p0", "p1", "p2"], cameras, [[1, 2], [0, 2], [0, 1]], settings, "cpu")
    normals = torch.nn.functional.normalize(torch.rand(30, 40, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    threads, made = torch.get_num_threads(), {}
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            made[count] = (
                raw_map_task(photo, greys[0], greys[1], greys[2], check=lambda: None)[0],
                _bilinear(normals, 61, 79),
            )
    finally:
        torch.set_num_threads(threads)
    (one, up_one), (two, up_two) = made[1], made[2]
    assert one.valid_share > 0.5 and torch.equal(up_one, up_two)
    for a, b in ((one.depth, two.depth), (one.normal, two.normal), (one.confidence, two.confidence)):
        assert np.array_equal(a, b, equal_nan=True)
    reference = torch.nn.functional.interpolate(normals.permute(2, 0, 1)[None], size=(61, 79), mode="bilinear")
    assert torch.allclose(up_one, reference[0].permute(1, 2, 0), atol=1e-5)  # the same resampling
