"""Guidance under real-time chunking (RTC): the rollout's RTC call shape, bit-identity with LeRobot's pi05 at λ = 0,
and the composition rule (RTC corrects the guided velocity; guidance scores the executed window [d, d + K))."""

import pytest
import torch

from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.inference.rtc import supports_rtc_inference

from lerobot_prefflow.backbones.protocol import NOISE_AT_1, EncodedObservation
from lerobot_prefflow.base import load_frozen_base, resolve_base
from lerobot_prefflow.guidance import (
    Guidance,
    GuidanceStats,
    RTCInputs,
    executed_offset,
    make_guided_denoise_fn,
    sample_guided_chunk,
)
from lerobot_prefflow.guidance_config import GuidanceConfig

from .conftest import make_policy
from .test_guidance import TargetScorer

H, PADDED, A, K = 20, 6, 4, 5


class PointBackbone:
    """A `FlowBackbone` whose data is one point mu: v(x_t, t) = (x_t − mu)/t, the exact flow velocity, so Euler
    lands on mu and every chunk step evolves on its own (no attention across steps). What one step's guidance or
    RTC correction does then stays on that step, which makes the composition checkable exactly."""

    time_convention = NOISE_AT_1
    chunk_size, padded_action_dim, action_dim, conditioning_dim, num_inference_steps = H, PADDED, A, 8, 4

    def __init__(self):
        self.mu = torch.linspace(-1, 1, H * PADDED).reshape(1, H, PADDED)

    def velocity(self, encoded, x_t, t):
        return (x_t - self.mu) / t[:, None, None]

    def sample_noise(self, batch_size, device):
        return torch.randn(batch_size, H, PADDED)

    def encoded(self, b=2):
        return EncodedObservation(torch.zeros(b, 3, 8), torch.ones(b, 3, dtype=torch.bool), None)


def rtc(delay: int, prev: torch.Tensor, horizon: int = 10) -> RTCInputs:
    return RTCInputs(RTCProcessor(RTCConfig(execution_horizon=horizon)), True, delay, prev, None)


def test_executed_offset_is_the_delay_clamped_to_the_chunk():
    assert [executed_offset(d, 20, 5) for d in (None, 0, 3, 15, 40)] == [0, 0, 3, 15, 15]


def test_rtc_corrects_the_guided_velocity_and_guidance_scores_the_executed_window():
    backbone, d, target = PointBackbone(), 3, torch.full((1, K, A), 2.0)
    encoded, noise = backbone.encoded(), torch.randn(2, H, PADDED, generator=torch.Generator().manual_seed(0))
    prev = torch.full((H - d, A), -3.0)  # the previous chunk's unexecuted tail, as the RTC queue hands it
    scorer = TargetScorer(target)

    def sample(lam, rtc_inputs, offset):
        return sample_guided_chunk(backbone, encoded, scorer, Guidance(lam, K), noise=noise.clone(),
                                   rtc=rtc_inputs, offset=offset)

    plain = sample(0.0, RTCInputs(), 0)
    assert torch.allclose(plain, backbone.mu.expand(2, -1, -1), atol=1e-5)  # the exact field lands on mu
    rtc_only = sample(0.0, rtc(d, prev), d)
    both = sample(1.0, rtc(d, prev), d)
    window, outside = slice(d, d + K), torch.ones(H, dtype=torch.bool)
    outside[window] = False
    # RTC pulls the prefix toward the leftover: fully on [0, d), fading to nothing at the horizon (10) ...
    assert ((rtc_only[:, :d, :A] - (-3.0)).abs() < (plain[:, :d, :A] - (-3.0)).abs()).all()
    assert torch.equal(rtc_only[:, 10:], plain[:, 10:])
    # ... guidance moves only the executed window [d, d + K) toward the scorer's optimum, on top of RTC ...
    assert torch.equal(both[:, outside], rtc_only[:, outside])
    assert ((both[:, window, :A] - 2.0).abs() < (rtc_only[:, window, :A] - 2.0).abs()).all()
    assert torch.equal(both[:, :, A:], rtc_only[:, :, A:])  # padding dims are never guided
    # ... and the composition is RTC's correction applied to the guided velocity, step by step.
    processor = RTCProcessor(RTCConfig(execution_horizon=10))
    guided_fn = make_guided_denoise_fn(backbone, encoded, scorer, Guidance(1.0, K), backbone.num_inference_steps,
                                       offset=d)
    by_hand, dt = noise.clone(), -1.0 / backbone.num_inference_steps
    for i in range(backbone.num_inference_steps):
        time = 1.0 + i * dt
        v = processor.denoise_step(by_hand, prev, d, time,
                                   lambda x, tt=torch.full((2,), time), i=i: guided_fn(x, tt, i))
        by_hand = by_hand + dt * v
    assert torch.equal(both, by_hand)
    # Guidance at offset 0 would fight RTC on steps [0, d) that the queue drops anyway.
    at_zero = sample(1.0, rtc(d, prev), 0)
    assert not torch.equal(at_zero[:, :d], rtc_only[:, :d])


def test_without_a_leftover_rtc_changes_nothing():
    backbone = PointBackbone()
    encoded, noise = backbone.encoded(), torch.randn(2, H, PADDED, generator=torch.Generator().manual_seed(1))
    scorer = TargetScorer(torch.zeros(1, K, A))
    first = sample_guided_chunk(backbone, encoded, scorer, Guidance(0.5, K), noise=noise.clone(),
                                rtc=rtc(0, None), offset=0)
    sync = sample_guided_chunk(backbone, encoded, scorer, Guidance(0.5, K), noise=noise.clone())
    assert torch.equal(first, sync)


# ----------------------------------------------------------------------------------------------------------------
# The policy, as lerobot-rollout --inference.type=rtc drives it
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rtc_policy(base_dir):
    policy = make_policy(base_dir, scored_steps=10, guidance=GuidanceConfig(weight=0.0))
    policy.config.rtc_config = RTCConfig(execution_horizon=10)  # what rollout's context does
    policy.init_rtc_processor()
    return policy


def test_rollout_accepts_the_policy_for_rtc(policy, rtc_policy):
    assert supports_rtc_inference(rtc_policy)  # LeRobot's own check: supports_rtc() and the call signature
    assert policy.rtc_processor is None and isinstance(rtc_policy.rtc_processor, RTCProcessor)


def test_lambda_zero_with_rtc_is_bit_identical_to_pi05_with_rtc(rtc_policy, base_dir, batch):
    pi05 = load_frozen_base(resolve_base(str(base_dir)), device="cpu")
    pi05.config.rtc_config = RTCConfig(execution_horizon=10)
    pi05.init_rtc_processor()
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(7))
    prev = torch.randn(10, 4, generator=torch.Generator().manual_seed(8))  # normalised, real dims, as the queue
    for delay in (0, 3):
        kw = {"inference_delay": delay, "prev_chunk_left_over": prev.clone()}
        want = pi05.predict_action_chunk(batch, noise=noise.clone(), **kw)
        got = rtc_policy.predict_action_chunk(batch, noise=noise.clone(), **kw)
        assert torch.equal(got, want), delay
    plain = pi05.predict_action_chunk(batch, noise=noise.clone())
    assert not torch.equal(want, plain)  # RTC did act
    rtc_policy.config.inference_mode = "base"
    try:
        assert torch.equal(rtc_policy.predict_action_chunk(batch, noise=noise.clone(), **kw), want)
    finally:
        rtc_policy.config.inference_mode = "guided"


def test_the_policy_scores_from_the_rtc_delay_and_warns_once_about_another_offset(rtc_policy, batch, caplog):
    noise = torch.randn(4, 50, 32, generator=torch.Generator().manual_seed(9))
    rtc_policy.config.guidance.weight = 0.5
    try:
        with caplog.at_level("WARNING"):
            for _ in range(2):
                rtc_policy.predict_action_chunk(batch, noise=noise.clone(), inference_delay=4,
                                                prev_chunk_left_over=torch.zeros(10, 4))
        assert rtc_policy.last_guidance_stats.scored_offset == 4
        assert sum("scored_offset=4" in r.message for r in caplog.records) == 1
        rtc_policy.config.rtc_config.enabled = False  # RTC off: the delay means nothing, the window is [0, K)
        rtc_policy.predict_action_chunk(batch, noise=noise.clone(), inference_delay=4)
        assert rtc_policy.last_guidance_stats.scored_offset == 0
    finally:
        rtc_policy.config.guidance.weight = 0.0
        rtc_policy.config.rtc_config.enabled = True


def test_select_action_refuses_rtc(rtc_policy, batch):
    with pytest.raises(ValueError, match="predict_action_chunk"):
        rtc_policy.select_action(batch)


def test_scored_offset_must_fit_the_chunk_and_match_the_pairs(base_dir, tmp_path):
    import json

    from lerobot_prefflow.data.schema import check_pairs_offset

    with pytest.raises(ValueError, match=r"scored_offset \+ K ≤ 50"):
        make_policy(base_dir, scored_offset=45)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "prefflow_pairs.json").write_text(json.dumps({"plan": {"scored_offset": 3}}))
    check_pairs_offset(tmp_path, 3)
    with pytest.raises(ValueError, match=r"--policy.scored_offset=3"):
        check_pairs_offset(tmp_path, 0)
    check_pairs_offset(tmp_path / "nowhere", 0)  # no metadata: converted before the option, offset 0
