"""Where Ray puts the actor ranks and the teacher (fake GPUs: Ray schedules them like real ones)."""

import sys

import pytest

from recipe.fire_vla.engine.workers.cluster import init_ray, place_roles


@pytest.fixture(scope="module")
def cluster():
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        pytest.skip("a Ray cluster is already running in this process")
    init_ray(num_cpus=4, object_store_mb=100, num_gpus=2)  # before `import ray`: it keeps Ray on loopback
    import ray

    yield
    ray.shutdown()


def _placed_gpus(world_size, with_teacher, gpu):
    """(actor options, teacher options, GPU ids seen by each role: ranks first, then the teacher)."""
    import ray
    from ray.util.placement_group import remove_placement_group

    @ray.remote
    class Probe:  # defined here, after init_ray, so that this module never imports ray first
        def gpus(self):
            return ray.get_gpu_ids()

    group, actors, teacher = place_roles(world_size, with_teacher=with_teacher, gpu=gpu)
    try:
        probes = [Probe.options(**o).remote() for o in actors + ([teacher] if teacher else [])]
        seen = ray.get([p.gpus.remote() for p in probes], timeout=60)
        for p in probes:
            ray.kill(p)
        return actors, teacher, seen
    finally:
        remove_placement_group(group)


def test_ranks_get_their_own_gpu_and_the_teacher_shares_rank0s(cluster):
    actors, teacher, (rank0, rank1, shared) = _placed_gpus(2, True, True)
    assert [o["num_gpus"] for o in actors] == [0.5, 1.0] and teacher["num_gpus"] == 0.5
    assert len(rank0) == len(rank1) == 1 and rank0 != rank1
    assert shared == rank0


def test_grpo_ranks_take_whole_gpus_and_cpu_runs_use_none(cluster):
    actors, teacher, (rank0, rank1) = _placed_gpus(2, False, True)
    assert teacher is None and [o["num_gpus"] for o in actors] == [1.0, 1.0]
    assert len(rank0) == len(rank1) == 1 and rank0 != rank1
    actors, teacher, seen = _placed_gpus(1, True, False)
    assert [o["num_gpus"] for o in actors + [teacher]] == [0, 0] and seen == [[], []]


def test_one_gpu_holds_a_rank_and_the_teacher(cluster):
    actors, teacher, (rank0, shared) = _placed_gpus(1, True, True)
    assert len(rank0) == 1 and shared == rank0


def test_too_few_gpus_is_one_clear_error(cluster):
    with pytest.raises(RuntimeError, match=r"trainer.world_size=3 \+ teacher needs 3 GPU"):
        place_roles(3, with_teacher=True, gpu=True, timeout_s=3)
