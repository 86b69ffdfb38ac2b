"""The replay benchmark runs end to end (its figures are for docs/replay.md, not asserted here)."""

import pytest

from replay import bench
from replay.cli import spec_for_scenario


def test_the_benchmark_uses_the_shapes_of_5m_vs_5m():
    spec = spec_for_scenario("5m_vs_5m")
    assert bench.SCENARIO_SPEC == (spec.n_agents, spec.obs_dim, spec.action_dim)
    t = bench.transitions_per_message(64)
    assert abs(sum(v.nbytes for v in bench.make_batch(t).values()) - 64 * 1024) < 64 * 1024 / t


@pytest.mark.slow(7)
def test_ingest_benchmark_measures_zmq_ingest_and_sampling_in_one_run():
    result = bench.ingest_benchmark(seconds=0.2, repeats=2, capacity=2000)
    for key in ("zmq_push_pull_mb_s", "replay_ingest_transitions_s", "replay_ingest_mb_s", "sample_minibatches_s"):
        assert result[key] > 0, key
    assert len(result["runs"]["ingest_transitions_s"]) == 2
    assert result["replay_share_of_zmq"] == result["replay_ingest_mb_s"] / result["zmq_push_pull_mb_s"]
    assert result["gaps"] == 0 and result["refused"] == 0  # nothing lost or refused on the way
    # the chunked run: the adder gathered several 64 KB batches per message, as actors do
    assert result["chunked_transitions_per_message"] > result["transitions_per_message"]
    assert result["chunked_ingest_mb_s"] > 0 and result["zmq_push_pull_chunk_mb_s"] > 0
    assert result["chunked_share_of_zmq"] == result["chunked_ingest_mb_s"] / result["zmq_push_pull_mb_s"]


@pytest.mark.slow(7)
def test_the_ingest_benchmark_runs_under_curve_too():
    """What encryption and authentication cost: the same benchmark with every replay connection under CURVE."""
    result = bench.ingest_benchmark(seconds=0.2, repeats=2, capacity=2000, chunk_kb=0, curve=True)
    assert result["curve"] and result["replay_ingest_mb_s"] > 0 and result["sample_minibatches_s"] > 0
    assert result["gaps"] == 0 and result["refused"] == 0


@pytest.mark.slow(30)
def test_a_tiny_soak_samples_every_process_and_reports_slopes_and_latency(tmp_path):
    """``bicnet bench soak`` end to end on a tiny budget (its figures are for docs/service.md)."""
    from experiments import soak

    result = soak.soak(1, minutes=0.1, every=2.0, warmup_minutes=0.0, work_dir=tmp_path, show_progress=False,
                       hidden=16, num_envs=4, max_steps=30, learning_starts=64)
    assert len(result["samples"]) >= 3
    for sample in result["samples"]:
        assert all(sample["rss_mb"][name] > 1 for name in soak.SERVICES), sample
    assert all(v is not None for v in result["memory_slope_mb_per_min"].values())
    assert set(result["memory_slope_replay_full_mb_per_min"]) == set(soak.SERVICES)
    assert result["restarts"] == {name: 0 for name in soak.SERVICES} and result["final_replay"]["refused"] == 0
    assert result["final_replay"]["inserted"] > 0 and result["min_actors_alive"] == 1
