"""The jobs of a build: one per recording, or time chunks of one, keyed for --resume."""

from __future__ import annotations

from fusion_data.dataset.jobs import Job, JobResult, plan_jobs
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.skips import Skip


def test_more_workers_than_recordings_cut_them_into_chunks(recording):
    entries = [Entry([recording(format="bag").path], "GL", "train", name="flight")]
    whole = plan_jobs(entries, 1)
    chunks = plan_jobs(entries, 3)
    assert [j.key for j in whole] == ["0000-flight-000"]
    assert [j.key for j in chunks] == ["0000-flight-000-of-003", "0000-flight-001-of-003", "0000-flight-002-of-003"]
    assert chunks[0].start_ns < chunks[0].stop_ns == chunks[1].start_ns < chunks[2].stop_ns
    # every frame time of the recording belongs to exactly one chunk
    for t in range(chunks[0].start_ns, chunks[2].stop_ns, 7_777_777):
        assert sum(j.holds(t) for j in chunks) == 1 and whole[0].holds(t)


def test_two_recordings_for_two_workers_stay_whole(recording):
    entries = [Entry([recording(format="bag").path], "GL", "train", name=n) for n in ("a", "b")]
    assert [j.key for j in plan_jobs(entries, 2)] == ["0000-a-000", "0001-b-000"]


def test_a_job_result_counts_skips_with_a_first_example():
    r = JobResult("0000-a-000", "a", 0)
    r.skip(Skip("few_scans", "first"))
    r.skip(Skip("few_scans", "second"))
    r.drop({"nonfinite": 3})
    r.drop({"nonfinite": 2, "range": 1})
    assert r.skipped == {"few_scans": 2} and r.examples == {"few_scans": "first"}
    assert r.dropped_points == {"nonfinite": 5, "range": 1}
    assert r.line() == "  a: 0 samples from 0 frames in 0.0 s; skipped: few_scans 2"
    assert Job(1, "b", [], "GL", None, chunk=2, chunks=3).key == "0001-b-002-of-003"
