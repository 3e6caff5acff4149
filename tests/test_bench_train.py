"""`inhand bench train`: end-to-end and collection-only frames per second from one run."""

import pytest

from writing_rl.apps.bench import bench_train


def test_bench_train_reports_both_rates_and_the_update_share():
    result = bench_train(settings=((4, 1024, 1),), batches=1)
    (row,) = result["results"]
    assert (row["num_envs"], row["frames_per_batch"], row["physics_threads"]) == (4, 1024, 1)
    e2e, collect = row["end_to_end_frames_per_s"], row["collect_only_frames_per_s"]
    assert 0 < e2e < collect  # the update costs time on top of collection
    assert row["update_share"] == pytest.approx(1 - e2e / collect)
    # no row is the training default here, so the top-level keys are the first row's
    assert result["end_to_end_frames_per_s"] == e2e
    assert result["collect_only_frames_per_s"] == collect
    assert result["statistic"] == "median" and result["batches"] == 1
    lo, hi = row["end_to_end_range"]
    assert lo <= e2e <= hi
    assert 0 < row["physics_share_of_collect"] < 1  # MuJoCo's step is a part of collection
