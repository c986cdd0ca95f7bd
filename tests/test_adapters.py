"""ActorCritic for every supported space: shapes, valid actions, gradients, and the distributions' maths."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation

from node_rl.adapters import ActorCritic, action_head, observation_size
from node_rl.adapters.distributions import BernoulliHead, CategoricalHead, DiagGaussianHead, MultiCategoricalHead

PAPER_ENVS = ["Acrobot-v1", "LunarLander-v3", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5", "HumanoidStandup-v5"]


class SpacesEnv(gym.Env):
    """A do-nothing environment with the given spaces, for space handling tests."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        assert self.action_space.contains(action), action
        return self.observation_space.sample(), 0.0, False, False, {}


TEST_SPACES = {
    "multidiscrete-actions": (spaces.Box(-1, 1, (3,)), spaces.MultiDiscrete([3, 2, 4], start=[1, 0, -2])),
    "multibinary-actions": (spaces.Box(-1, 1, (2, 2)), spaces.MultiBinary(5)),
    "dict-observations": (spaces.Dict({"position": spaces.Box(-5, 5, (2,)), "mode": spaces.Discrete(3),
                                       "flags": spaces.MultiBinary(2),
                                       "nested": spaces.Tuple((spaces.Discrete(2), spaces.Box(0, 1, (1,))))}),
                          spaces.Box(np.array([-1.0, 0.0]), np.array([1.0, 2.0]))),
    "discrete-start": (spaces.Discrete(4), spaces.Discrete(3, start=5)),
}


def _make(env_name):
    if env_name in TEST_SPACES:
        return FlattenObservation(SpacesEnv(*TEST_SPACES[env_name]))
    return FlattenObservation(gym.make(env_name))


def _ppo_loss(net, obs):
    with torch.no_grad():
        action, old_log_prob, _, _ = net.get_action_and_value(obs)
    _, log_prob, entropy, value = net.get_action_and_value(obs, action)
    advantage = torch.randn(len(obs))
    ratio = (log_prob - old_log_prob + 0.05 * torch.randn(len(obs))).exp()
    policy_loss = -torch.min(ratio * advantage, ratio.clamp(0.8, 1.2) * advantage).mean()
    return policy_loss + 0.5 * (value - torch.randn(len(obs))).pow(2).mean() - 0.01 * entropy.mean()


@pytest.mark.parametrize("torso", ["mlp", "node"])
@pytest.mark.parametrize("env_name", PAPER_ENVS + ["CartPole-v1", "Pendulum-v1"] + list(TEST_SPACES))
def test_actor_critic_for_every_environment(env_name, torso):
    torch.manual_seed(0)
    env = _make(env_name)
    net = ActorCritic.from_spaces(env.observation_space, env.action_space, torso=torso)
    obs = torch.as_tensor(np.stack([env.observation_space.sample() for _ in range(8)]), dtype=torch.float32)
    assert obs.shape == (8, observation_size(env.unwrapped.observation_space))
    action, log_prob, entropy, value = net.get_action_and_value(obs)
    assert action.shape == (8, *net.head.action_shape)
    assert log_prob.shape == entropy.shape == value.shape == (8,)
    assert net.get_value(obs).shape == (8,)
    for env_action in net.to_env(action):
        assert env.action_space.contains(env_action), env_action
    env.reset(seed=0)
    env.step(net.to_env(action)[0])
    _ppo_loss(net, obs).backward()
    for name, parameter in net.named_parameters():
        assert parameter.grad is not None and float(parameter.grad.abs().sum()) > 0, name
    if torso == "node":
        assert net.ode_nfe > 0


def test_box_actions_are_clipped_only_when_sent_to_the_env():
    space = spaces.Box(-0.5, 0.5, (3,))
    head = DiagGaussianHead(space)
    action = torch.tensor([[2.0, -3.0, 0.1]])
    np.testing.assert_allclose(head.to_env(action), [[0.5, -0.5, 0.1]])
    # The log-probability is of the unclipped sample.
    params = torch.zeros(1, 3)
    assert head.log_prob(params, action) < head.log_prob(params, torch.tensor([[0.5, -0.5, 0.1]]))


def test_gaussian_log_prob_and_entropy_match_torch_distributions():
    head = DiagGaussianHead(spaces.Box(-1, 1, (4,)))
    with torch.no_grad():
        head.log_std.copy_(torch.tensor([-1.0, 0.0, 0.5, 0.2]))
    mean = torch.randn(6, 4)
    action = torch.randn(6, 4)
    reference = torch.distributions.Independent(torch.distributions.Normal(mean, head.log_std.exp()), 1)
    torch.testing.assert_close(head.log_prob(mean, action), reference.log_prob(action))
    torch.testing.assert_close(head.entropy(mean), reference.entropy())


def test_categorical_log_prob_and_entropy_match_torch_distributions():
    head = CategoricalHead(spaces.Discrete(5))
    logits = torch.randn(7, 5)
    action = torch.randint(0, 5, (7,))
    reference = torch.distributions.Categorical(logits=logits)
    torch.testing.assert_close(head.log_prob(logits, action), reference.log_prob(action))
    torch.testing.assert_close(head.entropy(logits), reference.entropy())


def test_multidiscrete_log_prob_and_entropy_match_torch_distributions():
    head = MultiCategoricalHead(spaces.MultiDiscrete([3, 5]))
    logits = torch.randn(4, 8)
    action = torch.stack([torch.randint(0, 3, (4,)), torch.randint(0, 5, (4,))], dim=-1)
    first = torch.distributions.Categorical(logits=logits[:, :3])
    second = torch.distributions.Categorical(logits=logits[:, 3:])
    torch.testing.assert_close(head.log_prob(logits, action),
                               first.log_prob(action[:, 0]) + second.log_prob(action[:, 1]))
    torch.testing.assert_close(head.entropy(logits), first.entropy() + second.entropy())


def test_bernoulli_log_prob_and_entropy_match_torch_distributions():
    head = BernoulliHead(spaces.MultiBinary(3))
    logits = torch.randn(5, 3)
    action = torch.randint(0, 2, (5, 3)).float()
    reference = torch.distributions.Independent(torch.distributions.Bernoulli(logits=logits), 1)
    torch.testing.assert_close(head.log_prob(logits, action), reference.log_prob(action))
    torch.testing.assert_close(head.entropy(logits), reference.entropy())


def test_sampling_follows_the_distribution():
    torch.manual_seed(0)
    head = CategoricalHead(spaces.Discrete(3))
    logits = torch.log(torch.tensor([[0.2, 0.5, 0.3]])).expand(20000, 3)
    counts = torch.bincount(head.sample(logits), minlength=3).float() / 20000
    torch.testing.assert_close(counts, torch.tensor([0.2, 0.5, 0.3]), atol=0.02, rtol=0)
    gaussian = DiagGaussianHead(spaces.Box(-1, 1, (1,)))
    samples = gaussian.sample(torch.full((20000, 1), 0.3))
    assert abs(float(samples.mean()) - 0.3) < 0.03 and abs(float(samples.std()) - 1.0) < 0.03


@pytest.mark.parametrize("space", [
    spaces.Graph(node_space=spaces.Box(0, 1, (2,)), edge_space=None),
    spaces.Sequence(spaces.Discrete(3)),
    spaces.Text(8),
    spaces.Dict({"fine": spaces.Discrete(2), "bad": spaces.Sequence(spaces.Discrete(2))}),
])
def test_unsupported_observation_spaces_are_named(space):
    with pytest.raises(ValueError, match=r"unsupported observation space .*supported: Box, Discrete"):
        ActorCritic.from_spaces(space, spaces.Discrete(2))


@pytest.mark.parametrize("space", [spaces.Text(4), spaces.Tuple((spaces.Discrete(2), spaces.Discrete(3)))])
def test_unsupported_action_spaces_are_named(space):
    with pytest.raises(ValueError, match=r"unsupported action space .*supported: Discrete, Box, MultiDiscrete"):
        action_head(space)


def test_unknown_torso_and_separate_blocks():
    observation_space, action_space = spaces.Box(-1, 1, (3,)), spaces.Discrete(2)
    with pytest.raises(ValueError, match=r"torso must be one of \['mlp', 'node'\]"):
        ActorCritic.from_spaces(observation_space, action_space, torso="lstm")
    net = ActorCritic.from_spaces(observation_space, action_space, torso="node", shared=False, method="euler")
    assert len(net.ode_blocks) == 2 and net.shared_torso is None
    net.get_action_and_value(torch.randn(4, 3))
    assert net.ode_nfe == 8  # two blocks of four Euler steps


def test_reconstruction_loss_through_the_actor_critic():
    net = ActorCritic.from_spaces(spaces.Box(-1, 1, (5,)), spaces.Discrete(2), torso="node", reconstruction=True)
    obs = torch.randn(4, 5)
    net.get_action_and_value(obs)
    net.reconstruction_loss(obs).backward()
    assert net.shared_torso.encoder[0].weight.grad is not None


def test_actions_in_the_space_s_own_shape_score_the_same():
    # A rollout buffer shaped by the action space hands actions back in that shape.
    for space in (spaces.Box(-2, 2, ()), spaces.Box(-1, 1, (2, 3))):
        head = DiagGaussianHead(space)
        params = torch.randn(4, head.param_size)
        action = head.sample(params)
        reshaped = action.reshape(4, *space.shape)
        torch.testing.assert_close(head.log_prob(params, reshaped), head.log_prob(params, action))
    head = MultiCategoricalHead(spaces.MultiDiscrete([[2, 3], [4, 2]]))
    params = torch.randn(3, head.param_size)
    action = head.sample(params)
    torch.testing.assert_close(head.log_prob(params, action.reshape(3, 2, 2)), head.log_prob(params, action))


def test_env_actions_have_the_space_s_dtype():
    for space in (spaces.MultiDiscrete([3, 4], dtype=np.int32), spaces.Discrete(3, dtype=np.int32),
                  spaces.MultiBinary(3), spaces.Box(-1, 1, (2,), dtype=np.float64)):
        head = action_head(space)
        env_actions = head.to_env(head.sample(torch.zeros(5, head.param_size)))
        assert env_actions.dtype == space.dtype
        assert all(space.contains(a) for a in env_actions), space


def test_sampling_never_carries_a_gradient():
    params = torch.randn(3, 2, requires_grad=True)
    for head in (DiagGaussianHead(spaces.Box(-1, 1, (2,))), CategoricalHead(spaces.Discrete(2)),
                 BernoulliHead(spaces.MultiBinary(2))):
        assert not head.sample(params).requires_grad


@pytest.mark.parametrize("space", [spaces.Discrete(4), spaces.Box(-1, 1, (3,)), spaces.MultiDiscrete([2, 3]),
                                   spaces.MultiBinary(3)])
def test_sample_with_log_prob_scores_the_sample_as_log_prob_does(space):
    head = action_head(space)
    if isinstance(head, DiagGaussianHead):
        with torch.no_grad():
            head.log_std.copy_(torch.tensor([-0.5, 0.0, 0.7]))
    params = torch.randn(256, head.param_size)
    action, log_prob = head.sample_with_log_prob(params)
    torch.testing.assert_close(log_prob, head.log_prob(params, action), rtol=1e-5, atol=1e-5)


def test_actor_critic_act_matches_get_action_and_value_on_its_action():
    env_space, act_space = spaces.Box(-1, 1, (5,)), spaces.Box(-2, 2, (2,))
    for torso in ("mlp", "node"):
        net = ActorCritic.from_spaces(env_space, act_space, torso=torso)
        obs = torch.randn(8, 5)
        with torch.no_grad():
            action, log_prob, value = net.act(obs)
            _, expected_log_prob, _, expected_value = net.get_action_and_value(obs, action)
        torch.testing.assert_close(log_prob, expected_log_prob, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(value, expected_value)


@pytest.mark.parametrize("torso", ["mlp", "node"])
@pytest.mark.parametrize("act_space", [spaces.Box(-2, 2, (2,)), spaces.Discrete(3)], ids=["box", "discrete"])
def test_rollout_act_gives_acts_bits(torso, act_space):
    """The rollout's act, with what depends on the parameters alone made once, is act to the bit."""
    net = ActorCritic.from_spaces(spaces.Box(-1, 1, (5,)), act_space, torso=torso)
    if isinstance(net.head, DiagGaussianHead):
        with torch.no_grad():
            net.head.log_std.copy_(torch.tensor([-0.5, 0.7]))
    obs = torch.randn(8, 5)
    with torch.inference_mode():
        torch.manual_seed(0)
        expected = [net.act(obs) for _ in range(3)]
        torch.manual_seed(0)
        act = net.rollout_act()
        got = [act(obs) for _ in range(3)]
    for want, have in zip(expected, got):
        for a, b in zip(want, have):
            assert torch.equal(a, b)
