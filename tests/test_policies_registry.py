"""policies.load: named baselines, the expert, module:Class, registered loaders, errors."""

import gymnasium as gym
import numpy as np
import pytest

import hunt_env  # noqa: F401  (registers the ids)
import policies
from policies.base import Policy, PolicyAdapter
from policies.safety_filter import SafePolicy


@pytest.fixture(scope="module")
def env():
    e = gym.make("HuntForest-v0", depth_resolution=(16, 12), time_limit=2.0)
    yield e
    e.close()


class ActOnly:
    """A third party's policy: a no-argument constructor and act() only."""

    def act(self, observation):
        return np.zeros(4, dtype=np.float32)


class WithForEnv:
    def __init__(self, n_actions):
        self.n_actions = n_actions
        self.seeds = []

    @classmethod
    def for_env(cls, env):
        return cls(env.action_space.shape[0])

    def reset(self, seed=None):
        self.seeds.append(seed)

    def act(self, observation):
        return np.full(self.n_actions, 0.1, dtype=np.float32)


class NoAct:
    pass


@pytest.mark.parametrize("spec", ["hunt", "hover", "random"])
def test_named_policies_fly_one_step(env, spec):
    policy = policies.load(spec, env)
    assert isinstance(policy, Policy)
    obs, _ = env.reset(seed=0)
    policy.reset(0)
    a = policy.act(obs)
    assert a.shape == (4,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
    batched = {k: v[None] for k, v in obs.items()}
    a_b, state = policy.predict(batched, state=None, episode_start=np.array([True]))
    assert a_b.shape == (1, 4) and state is None
    env.step(a)


def test_hover_holds_position(env):
    policy = policies.load("hover", env)
    obs, info = env.reset(seed=1)
    policy.reset(1)
    p0 = info["p_W"].copy()
    for _ in range(50):  # 1 s
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        assert not terminated
    assert np.linalg.norm(info["p_W"] - p0) < 0.5


def test_random_is_seeded_by_reset(env):
    policy = policies.load("random", env)
    obs, _ = env.reset(seed=0)

    def actions(seed):
        policy.reset(seed)
        return np.array([policy.act(obs) for _ in range(5)])

    a, b, c = actions(3), actions(3), actions(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(a >= -1.0) and np.all(a <= 1.0)


def test_module_class_specs(env):
    p = policies.load(f"{__name__}:WithForEnv", env)  # for_env(env); predict supplied
    assert isinstance(p, Policy) and isinstance(p.policy, WithForEnv) and p.n_actions == 4
    p.reset(5)
    assert p.seeds == [5]
    p = policies.load(f"{__name__}:ActOnly", env)
    assert isinstance(p, PolicyAdapter)
    obs, _ = env.reset(seed=0)
    p.reset(7)  # supplied by the adapter
    a, _ = p.predict(obs)
    np.testing.assert_array_equal(a, np.zeros(4))
    with pytest.raises(TypeError, match="no act"):
        policies.load(f"{__name__}:NoAct", env)


def test_unknown_specs_name_the_value_and_the_known_ones(env):
    for spec in ("expert", "no_such_module:Policy", f"{__name__}:Missing"):
        with pytest.raises(ValueError) as exc:
            policies.load(spec, env)
        msg = str(exc.value)
        assert repr(spec) in msg or spec in msg
    # a registered prefix with a missing checkpoint names the file
    with pytest.raises(ValueError, match="model.zip"):
        policies.load("ppo:model.zip", env)
    with pytest.raises(ValueError, match=r"known: .*hover.*hunt.*random.*module:Class"):
        policies.load("expert", env)


def _loader(arg, env):
    policy = WithForEnv.for_env(env)
    policy.arg = arg
    return policy


def test_registered_loader_prefix(env):
    policies.register_loader("fake", _loader)
    try:
        p = policies.load("fake:path/to/model.zip", env)
        assert p.arg == "path/to/model.zip"
        assert "fake:<path>" in policies.known_specs()
        with pytest.raises(ValueError, match="already registered"):
            policies.register_loader("fake", _loader)
        with pytest.raises(ValueError, match="needs an argument"):
            policies.load("fake:", env)
        # A loader can be named lazily as "module:function" (imported on first use).
        policies.register_loader("lazy", f"{__name__}:_loader")
        assert policies.load("lazy:x", env).arg == "x"
    finally:
        policies.LOADERS.pop("fake", None)
        policies.LOADERS.pop("lazy", None)


def test_register_policy_name(env):
    policies.register_policy("zeros", lambda e: ActOnly())
    try:
        assert isinstance(policies.load("zeros", env), PolicyAdapter)
        with pytest.raises(ValueError, match="contain no ':'"):
            policies.register_policy("a:b", lambda e: ActOnly())
    finally:
        policies.NAMED_POLICIES.pop("zeros", None)


def test_with_safety_filter_wraps_the_policy(env):
    hover = policies.load("hover", env)
    safe = policies.with_safety_filter(hover, env)
    assert isinstance(safe, SafePolicy) and safe.policy is hover
    obs, _ = env.reset(seed=0)
    safe.reset(0)
    a = safe.act(obs)
    assert a.shape == (4,) and np.all(np.isfinite(a))
    assert safe.filter_stats["steps"] == 1


def test_hunt_with_a_json_config_sets_expert_and_nmpc_fields(env):
    """``hunt:<json>`` builds the expert with the given fields; a bad JSON or an unknown
    field is a ValueError that names it."""
    expert = policies.load('hunt:{"detection_bias_tau": 2.0, "nmpc": {"tilt_limit": 0.75}}', env)
    assert expert.config.detection_bias_tau == 2.0
    assert expert.nmpc.config.tilt_limit == 0.75 and expert.nmpc.n_tilt_rows == expert.nmpc.N
    assert expert.config.heading == "takeoff"  # the task's default is kept
    assert expert.nmpc.config.cbf_rate == 5.0  # fields not given keep the expert's default NMPC
    assert policies.load("hunt", env).nmpc.config.tilt_limit == pytest.approx(0.7853981633974483)
    paper = policies.load('hunt:{"standoff": "radial", "track_tilt_limit": null, "nmpc": {"tilt_limit": null, '
                          '"cbf_rate": 3.0}}', env)  # fmt: skip
    assert paper.nmpc.n_tilt_rows == 0 and paper.config.standoff == "radial"
    assert "hunt:<json>" in policies.known_specs()
    for spec, match in (("hunt:{tilt", "not a JSON object"), ("hunt:[1]", "JSON object"),
                        ('hunt:{"speedy": 1}', r"unknown HuntExpertConfig field\(s\) \['speedy'\]"),
                        ('hunt:{"nmpc": {"tilt": 1}}', r"unknown NmpcConfig field\(s\) \['tilt'\]"),
                        ('hunt:{"nmpc": null}', r'"nmpc" entry must be a JSON object')):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            policies.load(spec, env)
