"""The server's parts tested alone, without HTTP: keys made from stored items (``make_key``), items
as BVH (``bvh_of``), the search job runner (``run_job``) and queue, the limits, and the app's shape
(route functions at module level, given their state by injection).

Searches here are fake functions that report a given error curve, so that each job outcome
(converged, max_iter, time_limit, cancelled, failed) is reached on purpose, at any machine speed.
"""
from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi import HTTPException

from dcmm.search import key_from_motion
from dcmm.errors import InputError
from dcmm.generate import clip_to_motion, generate, sample_latents
from dcmm.io.bvh import format_bvh, parse_bvh
from dcmm.kinematics import motion_to_local
from dcmm.server.app import create_app
from dcmm.server.items import add_motion, bvh_of, make_key, store_generated
from dcmm.server.jobs import Job, JobQueue, run_job
from dcmm.server.limits import ServerLimits, check_clip_seconds, check_export_frames
from dcmm.server.schemas import KeySpec
from dcmm.server.sessions import Item, Session, Store
from tests.test_server import _shared_model, model_bvh


@pytest.fixture(scope="module")
def model():
    return _shared_model()


@pytest.fixture()
def store():
    return Store(64 * 1024 * 1024)


def clip_item(model, store, fps: float = 30.0) -> Item:
    """A stored BVH clip of the model's skeleton (a generated clip written at ``fps``)."""
    return add_motion(model.spec, store, model_bvh(model, 5, fps), "takes/walk30.bvh", source="test")


def sample_item(model, store) -> Item:
    z = sample_latents(1, model.latent_dim, 7).numpy()
    return store_generated(store, "sample", "sample 7.0", generate(model.net, z)[0], z[0])


# ---------------------------------------------------------------- make_key


def test_make_key_from_a_clip_is_its_frame_named_by_the_item(model, store):
    spec, T = model.spec, model.net.cfg.frames
    item = clip_item(model, store)
    joints = ["UpperArm_L", "root"]
    key = make_key(spec, T, store, 0, KeySpec(clip_id=item.id, frame=12, target_frame=4, joints=joints))
    want = key_from_motion(spec, item.motion, 12, joints, 4)
    np.testing.assert_array_equal(key.pose, want.pose)
    np.testing.assert_array_equal(key.mask, spec.joint_mask(joints))
    np.testing.assert_array_equal(key.local_rot, motion_to_local(item.motion)[0][12])  # the file's own frame
    assert (key.frame, key.joints, key.group) == (4, joints, want.group)
    assert key.label == "walk30.bvh:12" and want.label != key.label  # the store's name, not the file's source


def test_make_key_from_a_result_is_its_clip_frame(model, store):
    spec, T = model.spec, model.net.cfg.frames
    item = sample_item(model, store)
    key = make_key(spec, T, store, 0, KeySpec(clip_id=item.id, frame=7, joints=["Head"]))
    np.testing.assert_array_equal(key.pose, item.x[7].astype(np.float64))
    np.testing.assert_array_equal(key.mask, spec.joint_mask(["Head"]))
    assert (key.frame, key.label, key.joints) == (None, "sample 7.0:7", ["Head"])
    whole = make_key(spec, T, store, 1, KeySpec(clip_id=item.id, frame=0))
    assert whole.mask is None and whole.joints is None


def test_make_key_names_the_key_and_the_problem(model, store):
    spec, T = model.spec, model.net.cfg.frames
    clip, result = clip_item(model, store), sample_item(model, store)
    with pytest.raises(HTTPException, match=rf"key 2: target_frame {T} is outside the generated clip") as e:
        make_key(spec, T, store, 2, KeySpec(clip_id=result.id, frame=0, target_frame=T))
    assert e.value.status_code == 422
    n = clip.motion.num_frames
    with pytest.raises(HTTPException, match=rf"key 1: frame {n} is outside {clip.id} \(0..{n - 1}\)"):
        make_key(spec, T, store, 1, KeySpec(clip_id=clip.id, frame=n))
    with pytest.raises(HTTPException, match=rf"frame {T} is outside {result.id} \(0..{T - 1}\)"):
        make_key(spec, T, store, 0, KeySpec(clip_id=result.id, frame=T))
    for item in (clip, result):  # an unknown joint: the features layer's message (422 through the app)
        with pytest.raises(InputError, match="no joint 'Nope' in the model's skeleton"):
            make_key(spec, T, store, 0, KeySpec(clip_id=item.id, frame=0, joints=["Nope"]))
    with pytest.raises(HTTPException) as e:
        make_key(spec, T, store, 0, KeySpec(clip_id="nope", frame=0))
    assert e.value.status_code == 404


# ---------------------------------------------------------------- bvh_of


def test_bvh_of_caches_the_own_rate_text_and_counts_it(model, store):
    item = sample_item(model, store)
    before = store.used_bytes
    text = bvh_of(model.spec, store, item)
    assert text == format_bvh(clip_to_motion(model.spec, item.x, source=item.label))
    assert item.bvh_text is text and store.used_bytes == before + len(text)
    assert bvh_of(model.spec, store, item) is text  # decoded once
    assert bvh_of(model.spec, store, item, model.spec.fps * (1 + 1e-9)) is text  # the same rate up to rounding


def test_bvh_of_resamples_a_clip(model, store):
    item = clip_item(model, store, fps=30.0)
    lrot, lpos = motion_to_local(item.motion)
    half = parse_bvh(bvh_of(model.spec, store, item, 15.0), source="half")
    assert half.fps == pytest.approx(15.0) and half.num_frames == len(lrot[::2])
    got_rot, got_pos = motion_to_local(half)  # an integer ratio: every second frame, exactly
    np.testing.assert_allclose(np.abs(np.sum(got_rot * lrot[::2], axis=-1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(got_pos, lpos[::2], atol=1e-4)
    odd = parse_bvh(bvh_of(model.spec, store, item, 24.0), source="odd")  # 30 -> 24: slerp
    assert odd.num_frames == math.floor((item.motion.num_frames - 1) / 30.0 * 24.0) + 1
    assert item.bvh_text is not None and "Frame Time: 0.0333" in item.bvh_text  # the original text stays


def test_export_and_clip_limits(model):
    check_export_frames("clip", 88, 30.0, 240.0)  # 3 s at 240 fps: fine
    with pytest.raises(HTTPException, match=r"lasts 600.0 s: at 240 fps that is 144001 frames.*fps <= 60") as e:
        check_export_frames("clip", 18_000, 30.0, 240.0)
    assert e.value.status_code == 422
    check_clip_seconds("a.bvh", 18_000, 1 / 30)
    with pytest.raises(HTTPException, match="a.bvh: the clip has no frames"):
        check_clip_seconds("a.bvh", 0, 1 / 30)
    with pytest.raises(HTTPException, match="over this server's limit of 600 s"):
        check_clip_seconds("a.bvh", 18_001, 1 / 30)
    with pytest.raises(HTTPException, match="max_iter 51 is over this server's limit of 50"):
        ServerLimits(max_iter=50).check_max_iter(51)


# ---------------------------------------------------------------- run_job


def fake_search(errors: list[float], fail_at: int | None = None):
    """A search that reports ``errors`` one iteration at a time and stops when told to."""
    def search(progress):
        best = math.inf
        for i, e in enumerate(errors, 1):
            if i == fail_at:
                raise RuntimeError("the generator broke")
            best = min(best, e)
            if progress(i, best):
                break
        return SimpleNamespace(error=best, iterations=i)
    return search


class Finish:
    """Stores a result item for a finished search and remembers what it was given."""

    def __init__(self, fail: bool = False):
        self.calls, self.fail = [], fail

    def __call__(self, job, r):
        self.calls.append((job, r))
        if self.fail:
            raise HTTPException(413, "the result does not fit the store")
        return Item(id="r1", kind="keypose", label="keypose")


def new_job(time_limit: float = 100.0) -> Job:
    return Job(id="j1", max_iter=10, time_limit=time_limit)


@pytest.mark.parametrize("errors, reason", [([1.0, 0.5, 0.001], "converged"), ([1.0, 0.5], "max_iter")])
def test_run_job_stores_the_result(errors, reason):
    job, finish = new_job(), Finish()
    run_job(job, fake_search(errors), tol=0.01, finish=finish)
    assert (job.status, job.stop_reason, job.result_id) == ("done", reason, "r1")
    assert (job.iteration, job.best_error) == (len(errors), min(errors))
    assert len(finish.calls) == 1 and finish.calls[0][0] is job and job.finished is not None


def test_run_job_stops_at_its_time_limit_and_keeps_the_best():
    now = [0.0]
    seen = []

    def tick(job):  # one second per iteration, on the job's own clock
        seen.append(job.iteration)
        now[0] += 1.0

    job = new_job(time_limit=2.5)
    run_job(job, fake_search([5.0, 4.0, 3.0, 2.0, 1.0]), 0.01, Finish(), clock=lambda: now[0], on_progress=tick)
    assert seen == [1, 2, 3] and (job.status, job.stop_reason, job.best_error) == ("done", "time_limit", 3.0)


def test_run_job_cancelled_running_or_queued_keeps_no_result():
    def cancel_at_2(job):
        if job.iteration == 2:
            job.stop()

    job, finish = new_job(), Finish()
    run_job(job, fake_search([3.0, 2.0, 1.0]), 0.01, finish, on_progress=cancel_at_2)
    assert (job.status, job.stop_reason, job.result_id, job.iteration) == ("cancelled", "cancelled", None, 2)
    assert finish.calls == []
    queued = new_job()
    queued.stop()  # a queued job ends at once; its search never starts
    assert (queued.status, queued.stop_reason) == ("cancelled", "cancelled")
    run_job(queued, fake_search([1.0], fail_at=1), 0.01, finish)
    assert queued.status == "cancelled" and finish.calls == []
    queued.stop()  # a finished job stays as it is
    assert queued.status == "cancelled"


def test_run_job_reports_a_failing_search_or_result():
    job = new_job()
    run_job(job, fake_search([3.0, 2.0, 1.0], fail_at=2), 0.01, Finish())
    assert (job.status, job.error, job.result_id) == ("failed", "RuntimeError: the generator broke", None)
    job = new_job()
    run_job(job, fake_search([3.0]), 0.01, Finish(fail=True))  # the result cannot be stored: no job stuck running
    assert job.status == "failed" and "does not fit the store" in job.error and not job.active


def test_run_job_reports_non_finite_errors_as_none():
    job = new_job()
    run_job(job, fake_search([math.nan]), 0.01, Finish())
    assert job.best_error is None and job.to_json().best_error is None


def test_job_queue_bounds_waiting_jobs_and_shows_each_session_its_own():
    release = threading.Event()
    queue = JobQueue(workers=1, max_pending=1)
    mine, other = Session("a", Store(1024)), Session("b", Store(1024))
    try:
        job = Job(id="j1", max_iter=1, time_limit=10.0, owner=mine)
        queue.submit(job, lambda progress: release.wait(30) and SimpleNamespace(error=0.0, iterations=1), 0.01,
                     Finish())
        with pytest.raises(HTTPException) as e:
            queue.submit(Job(id="j2", max_iter=1, time_limit=10.0, owner=mine), fake_search([1.0]), 0.01, Finish())
        assert e.value.status_code == 429 and "j2" not in queue.jobs
        assert queue.get(mine, "j1") is job
        for session, job_id in ((other, "j1"), (mine, "nope")):
            with pytest.raises(HTTPException) as e:
                queue.get(session, job_id)
            assert e.value.status_code == 404
    finally:
        release.set()
        queue.shutdown()


# ---------------------------------------------------------------- the app's shape


def test_routes_are_module_functions_given_their_state(model):
    """No handler closes over create_app's locals: each is a module-level function of a routes module
    that gets its state injected, and the app serves every one of them."""
    from dcmm.server.routes import ROUTERS

    app = create_app(model=model)
    endpoints = [r.endpoint for router in ROUTERS for r in router.routes]
    assert len(endpoints) == 20  # 18 of the editor, 2 for the Blender add-on (sample/placed, transition/poses)
    for fn in endpoints:
        assert fn.__module__.startswith("dcmm.server.routes."), fn.__qualname__
        assert "<locals>" not in fn.__qualname__ and fn.__closure__ is None, fn.__qualname__
    served = {(m, r.path) for router in ROUTERS for r in router.routes for m in r.methods}
    documented = {(m.upper(), p) for p, ops in app.openapi()["paths"].items() for m in ops}
    assert served == documented
    state = app.state.editor
    assert state.model is model and state.sessions is app.state.sessions and state.frames == model.net.cfg.frames


def test_one_session_cannot_fill_the_queue_for_the_others(monkeypatch):
    import dcmm.server.jobs as jobs_mod

    monkeypatch.setattr(jobs_mod, "MAX_PENDING_PER_SESSION", 2)
    release = threading.Event()
    queue = JobQueue(workers=1, max_pending=10)
    mine, other = Session("a", Store(1024)), Session("b", Store(1024))
    held = lambda progress: release.wait(30) and SimpleNamespace(error=0.0, iterations=1)  # noqa: E731
    try:
        for k in range(2):
            queue.submit(Job(id=f"m{k}", max_iter=1, time_limit=10.0, owner=mine), held, 0.01, Finish())
        with pytest.raises(HTTPException) as e:
            queue.submit(Job(id="m2", max_iter=1, time_limit=10.0, owner=mine), held, 0.01, Finish())
        assert e.value.status_code == 429 and "this session has 2 searches" in e.value.detail
        queue.submit(Job(id="o0", max_iter=1, time_limit=10.0, owner=other), held, 0.01, Finish())  # the others go on
        assert "o0" in queue.jobs and "m2" not in queue.jobs
    finally:
        release.set()
        queue.shutdown()


def test_a_validation_error_names_a_huge_field_by_its_first_characters():
    from dcmm.server.app import error_without_input

    e = error_without_input({"loc": ("body", "rotations", "k" * 300_000), "msg": "bad", "type": "value_error"})
    assert e["loc"] == ["body", "rotations", "k" * 64] and len(str(e)) < 400
