"""FrankaKitchen: the scripted IK controller is Markov (its action is a function of the state alone) and completes
its tasks in the real env, and the generated datasets load back through the trainer's loader with the expected
spaces, reference scores and return mix."""

from __future__ import annotations

import numpy as np
import pytest

from clients.envs import make_env
from clients.envs.reset_noise import DEFAULT_RESET_NOISE
from trainer.data.loaders import load_offline_dataset
from trainer.datagen.kitchen import (
    COMPLETE_ORDER,
    default_id,
    generate_kitchen,
    make_kitchen_env,
    run_episode,
    task_plan,
)
from trainer.datagen.kitchen_controller import OTHER_TASKS, KitchenController
from trainer.datagen.kitchen_ik import FrankaIK, rot_axis, rot_z, rotvec_between


def test_rotvec_between_recovers_a_turn() -> None:
    np.testing.assert_allclose(rotvec_between(np.eye(3), rot_z(0.7)), [0.0, 0.0, 0.7], atol=1e-9)
    np.testing.assert_allclose(rotvec_between(rot_z(0.3), rot_z(0.3)), np.zeros(3), atol=1e-9)
    np.testing.assert_allclose(rot_axis(np.array([0.0, 0.0, 1.0]), 0.7), rot_z(0.7), atol=1e-12)


def test_reset_noise_gives_each_seed_its_own_start() -> None:
    env = make_kitchen_env()
    starts = [np.array(env.reset(seed=s)[0]["observation"]) for s in (0, 1, 0)]
    qpos = np.array(env.unwrapped.data.qpos)
    env.close()
    # Seeds differ by more than the env's own observation noise (0.001 rad on the robot); a seed repeats.
    assert np.abs(starts[0][:9] - starts[1][:9]).max() > 0.01
    np.testing.assert_array_equal(starts[0], starts[2])
    plain = make_env("FrankaKitchen-v1", tasks_to_complete=list(COMPLETE_ORDER))
    plain.reset(seed=0)
    moved = np.abs(qpos[:7] - np.array(plain.unwrapped.data.qpos)[:7])
    plain.close()
    assert 0 < moved.max() <= 0.05 + 1e-9  # robot ratio 0.5 x pos_noise_amp 0.1
    with pytest.raises(ValueError, match="reset_noise key"):
        make_env("irvs/FrankaKitchen-v1", tasks_to_complete=["microwave"], reset_noise={"arm": 1.0})


def test_ik_moves_the_hand_to_a_target() -> None:
    env = make_kitchen_env()
    env.reset(seed=0)
    ik = FrankaIK(env)
    target, rot = ik.ee_pos + np.array([-0.1, 0.1, -0.1]), ik.ee_rot
    for _ in range(25):
        ik.observe()
        env.step(ik.action(target, rot, 0.04))
    ik.observe()
    assert np.linalg.norm(ik.ee_pos - target) < 0.01
    env.close()


@pytest.mark.parametrize("height", [0.03, 0.12])
def test_the_microwave_grip_point_is_the_bar_at_the_hand_height(height: float) -> None:
    # A hand above the handle's middle is on the approach line already (the bar is vertical, 26 cm between its
    # posts): the grip point follows its height, up to 6 cm from the middle.
    env = make_kitchen_env()
    env.reset(seed=0)
    ik = FrankaIK(env)
    microwave = KitchenController(ik, ["microwave"]).plan[0]
    site = ik.site_pos(microwave.site)
    target = site + np.array([0.0, -0.15, height])
    for _ in range(30):
        ik.observe()
        env.step(ik.action(target, ik.nominal_ee_rot, 0.04))
    ik.observe()
    grip = microwave._frame(ik)[4]
    env.close()
    assert np.linalg.norm(ik.ee_pos - target) < 0.01
    assert np.allclose(grip[:2], ik.site_pos(microwave.site)[:2], atol=1e-9)
    assert grip[2] - site[2] == pytest.approx(min(ik.ee_pos[2] - site[2], 0.06), abs=1e-6)


def test_controller_opens_the_microwave_from_reset() -> None:
    env = make_kitchen_env()
    record = run_episode(env, ["microwave"], seed=0, rng=np.random.default_rng(0))
    env.close()
    assert record.rewards.sum() == 1.0
    microwave = record.observations["achieved_goal"]["microwave"]
    assert microwave[0, 0] > -0.05 and microwave[-1, 0] < -0.45  # closed at reset, open (goal -0.75 +- 0.3)
    # The episode stops once the plan is over: the door open past its done angle and the hand clear of it.
    assert len(record.actions) < 90
    assert np.all(np.abs(record.actions) <= 1.0)


@pytest.mark.parametrize(
    "plan",
    [list(COMPLETE_ORDER), ["bottom burner", "hinge cabinet", "top burner", "light switch"]],
    ids=["complete", "other objects"],
)
def test_controller_is_markov(plan: list[str]) -> None:
    """At random steps of a noisy episode, a controller built afresh on another env and handed only the state
    (qpos, qvel) asks for exactly the action the running one asks for: no step counters, no frozen targets, nothing
    kept from the episode's reset."""
    env, other = make_kitchen_env(), make_kitchen_env()
    other.reset(seed=123)  # another start: nothing of this episode's reset may matter
    rng = np.random.default_rng(5)
    checks = set(rng.choice(150, size=12, replace=False).tolist())
    seen: list[str] = []

    def compare(step: int, controller: KitchenController) -> None:
        if step not in checks:
            return
        data = env.unwrapped.data
        qpos, qvel = np.array(data.qpos), np.array(data.qvel)
        running = controller.act()
        fresh = KitchenController(FrankaIK(other), plan)
        np.testing.assert_allclose(fresh.act(qpos, qvel), running, rtol=0, atol=1e-9)
        seen.append(fresh.command().phase)

    record = run_episode(env, plan, seed=3, rng=rng, noise=0.05, to_limit=True, on_step=compare)
    env.close()
    other.close()
    assert len(seen) == len([s for s in checks if s < len(record.actions)]) >= 10
    # The checks fall in different phases of more than one task.
    assert len({phase.split(":")[0] for phase in seen}) >= 2 and len(set(seen)) >= 4


def test_other_objects_are_worked_so_their_joints_record_it() -> None:
    """The burner knobs and the hinge cabinet end past their done angles (visible in the observation), not
    touched and left as they were."""
    env = make_kitchen_env()
    last: dict[str, KitchenController] = {}
    record = run_episode(
        env, list(OTHER_TASKS), seed=1, rng=np.random.default_rng(1), on_step=lambda _, c: last.update(c=c)
    )
    controller = last["c"]
    controller.ik.observe()
    env.close()
    assert controller.finished and len(record.actions) < 280
    for task in controller.plan:
        assert task.done(controller.ik), task.name
    qpos = record.observations["observation"][-1]
    # Observation layout: robot qpos (9) and qvel (9), then the objects' qpos from joint 9 (knob 1) on.
    knob2, knob4, right_door = qpos[18 + 2], qpos[18 + 6], qpos[18 + 12]
    assert knob2 < -0.5 and knob4 < -0.5 and right_door > 0.4


def test_task_plans_follow_the_d4rl_split() -> None:
    rng = np.random.default_rng(0)
    assert task_plan("complete", rng) == list(COMPLETE_ORDER)
    targets = set(COMPLETE_ORDER)

    def kept(plan: list[str]) -> list[str]:
        return [task for task in plan if task in targets]

    mixed = [task_plan("mixed", rng) for _ in range(200)]
    partial = [task_plan("partial", rng) for _ in range(200)]
    for plan in mixed + partial:
        # Four distinct objects; the target tasks kept stay in the complete order and at their places in it.
        assert len(plan) == 4 and len(set(plan)) == 4
        assert set(plan) <= targets | set(OTHER_TASKS)
        assert all(task == COMPLETE_ORDER[i] for i, task in enumerate(plan) if task in targets)
    # mixed keeps one to three target tasks, never all four; every target task is in some episode.
    assert {len(kept(p)) for p in mixed} == {1, 2, 3}
    assert {task for p in mixed for task in kept(p)} == targets
    # partial: about half the complete four, the rest two or three of them.
    complete = sum(p == list(COMPLETE_ORDER) for p in partial)
    assert 60 < complete < 140 and {len(kept(p)) for p in partial} == {2, 3, 4}
    with pytest.raises(ValueError, match="variant"):
        task_plan("expert", rng)


def test_datasets_load_back_with_spaces_scores_and_returns(tmp_path) -> None:
    complete = load_offline_dataset(
        str(generate_kitchen(str(tmp_path / "c"), variant="complete", episodes=1, seed=0, progress=False))
    )
    mixed = load_offline_dataset(
        str(generate_kitchen(str(tmp_path / "m"), variant="mixed", episodes=1, seed=1, progress=False))
    )
    for data in (complete, mixed):
        assert data.env_id == "irvs/FrankaKitchen-v1"
        assert data.env_kwargs["tasks_to_complete"] == list(COMPLETE_ORDER)
        assert data.env_kwargs["reset_noise"] == DEFAULT_RESET_NOISE
        # achieved_goal (11) + desired_goal (11) + observation (59), flattened in sorted key order.
        assert data.obs_keys[0] == "achieved_goal/kettle" and data.obs_keys[-1] == "observation"
        assert (data.obs_dim, data.act_dim) == (81, 9)
        assert data.action_low == [-1.0] * 9 and data.action_high == [1.0] * 9
        assert (data.ref_min_score, data.ref_max_score) == (0.0, 4.0)
    # The complete episode ends when the fourth task is done; mixed never finishes all four.
    assert complete.episodes[0].total_reward == 4.0 and complete.episodes[0].terminated
    assert 0.0 < mixed.episodes[0].total_reward < 4.0
    # A mixed episode runs to the env's own 280-step limit (a time-limit truncation), as evaluation does.
    assert len(mixed.episodes[0]) == 280 and not mixed.episodes[0].terminated
    assert complete.dataset_id == default_id("complete") == "irvs/kitchen/complete-v3"


def test_partial_dataset_loads_back(tmp_path) -> None:
    data = load_offline_dataset(
        str(generate_kitchen(str(tmp_path / "p"), variant="partial", episodes=1, seed=2, progress=False))
    )
    assert data.dataset_id == "irvs/kitchen/partial-v3"
    assert (data.obs_dim, data.act_dim) == (81, 9)
    plan = task_plan("partial", np.random.default_rng(2))
    # Every episode runs until the env ends it: all four target tasks, or the 280-step limit.
    assert 0.0 <= data.episodes[0].total_reward <= sum(task in COMPLETE_ORDER for task in plan)
    assert data.episodes[0].terminated or len(data.episodes[0]) == 280
