"""The learner's batch from wire-decoded chunks is the local trainer's batch from the same rollout's chunk, number
for number (through the real wire encoding); the ingest's stale-chunk (drop / correct / vtrace) / rejection /
queue-full handling counts what it does, and a V-trace-corrected chunk trains like a fresh one at equal weights."""

import dataclasses

import numpy as np
import pytest
import torch

from saavn_common.bus import wire
from saavn_common.telemetry import LearnerMetrics
from saavn_common.env.config import EnvConfig
from saavn_common.env.vector import VectorEnv
from saavn_common.rl.actor import RolloutActor, build_models
from saavn_common.rl.config import ModelConfig, PPOConfig
from saavn_common.rl.ppo import PPOLearner, with_advantages
from saavn_common.rl.offpolicy import revalue_chunk, vtrace_chunk
from saavn_common.rl.trajectory import Batch, RolloutStorage, batch_from_chunks, chunk_spec
from saavn_common.rl.variants import parse_variant
from services.learner.learner import ChunkIngest, reward_bound

import rl_helpers  # noqa: F401  (one torch thread per xdist worker)
from env_world import nine_node_world as _world

T, K = 12, 3



def _setup(variant: str = "saavn:PVC", seed: int = 1):
    torch.manual_seed(seed)
    env_cfg = parse_variant(variant).env_config(dataclasses.replace(EnvConfig(), max_steps=5), 1)
    venv = VectorEnv(_world(), "", K, env_cfg, seed=seed)
    models = build_models(venv, ModelConfig.preset("small"), torch.device("cpu"))
    actor = RolloutActor(venv, models.agent, models.attacker, torch.device("cpu"))
    actor.restart(seed)
    spec = chunk_spec(venv.obs_spec, venv.head_sizes, venv.num_attackers, T, 64)
    storage = RolloutStorage(spec, K)
    return venv, models, actor, storage, spec


def _roll(actor, storage, models, seq: int, version: int = 0):
    """One rollout → (the local trainer's batch of it, its chunk as a worker publishes it)."""
    eps = actor.rollout(storage)
    chunk = storage.chunk(run_id="r1", worker_id="w1", seq=seq, policy_version=version, episodes=eps)
    ref = batch_from_chunks([chunk], models.learned)
    ref = Batch(**{f.name: ({k: x.clone() for k, x in v.items()} if isinstance(v, dict) else
                            v.clone() if isinstance(v, torch.Tensor) else v)
                   for f in dataclasses.fields(ref) for v in [getattr(ref, f.name)]})
    return ref, chunk


def _same(a: Batch, b: Batch) -> None:
    for f in dataclasses.fields(Batch):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "obs":
            assert x.keys() == y.keys(), f.name
            for k in x:
                assert torch.equal(x[k], y[k]), f"{f.name}[{k}]"
        elif x is None or y is None:
            assert x is None and y is None, f.name
        else:
            assert x.dtype == y.dtype and torch.equal(x, y), f.name


@pytest.mark.parametrize("variant", ["saavn:PVC", "avn"])
def test_one_chunk_through_the_wire_is_the_local_trainers_batch(variant):
    venv, models, actor, storage, spec = _setup(variant)
    for seq in range(2):  # the second rollout starts mid-episode: hidden0, masks[0], prev actions carried over
        ref, chunk = _roll(actor, storage, models, seq)
        got = wire.decode(wire.encode(chunk), wire.TrajectoryChunk, spec=spec, run_id="r1")
        assert got.steps == T * K and got.seq == seq
        _same(ref, batch_from_chunks([got], models.learned))


def test_two_chunks_concatenate_along_b_and_train_identically():
    venv, models, actor, storage, spec = _setup()
    refs, chunks = zip(*[_roll(actor, storage, models, s) for s in range(2)])
    chunks = [wire.decode(c.encode(), wire.TrajectoryChunk, spec=spec) for c in chunks]
    assembled = batch_from_chunks(chunks, models.learned)
    assert assembled.B == 2 * K and assembled.T == T
    for k in refs[0].obs:
        assert torch.equal(assembled.obs[k], torch.cat([r.obs[k] for r in refs], 1)), k
    for f in ("masks", "rewards", "agent_action", "attacker_action", "attacker_logp", "attacker_value"):
        assert torch.equal(getattr(assembled, f), torch.cat([getattr(r, f) for r in refs], 1)), f
    assert torch.equal(assembled.agent_hidden0, torch.cat([r.agent_hidden0 for r in refs], 0))
    assert torch.equal(assembled.attacker_bootstrap, torch.cat([r.attacker_bootstrap for r in refs], 0))
    # one chunk's update equals the local update on the storage batch (same nets, same minibatch RNG)
    cfg = dataclasses.replace(PPOConfig(), epochs=1, num_minibatches=1)
    state = ({k: v.clone() for k, v in models.agent.state_dict().items()},
             {k: v.clone() for k, v in models.attacker.state_dict().items()})
    stats = []
    for batch in (refs[0], batch_from_chunks(chunks[:1], models.learned)):
        models.agent.load_state_dict(state[0])
        models.attacker.load_state_dict(state[1])
        stats.append(PPOLearner(models.agent, models.attacker, cfg, seed=3).update(batch))
    assert stats[0] == stats[1]


def _ingest(spec, **kw) -> tuple[ChunkIngest, LearnerMetrics]:
    m = LearnerMetrics("r1", "learner")
    opts = dict(maxsize=4, max_lag=1, stale="drop")
    opts.update(kw)
    return ChunkIngest(spec, "r1", m, **opts), m


def _sample(m: LearnerMetrics, name: str, **labels) -> float:
    v = m.registry.get_sample_value(name, labels or None)
    return 0.0 if v is None else v


def test_stale_chunks_are_dropped_and_counted():
    venv, models, actor, storage, spec = _setup()
    _, chunk = _roll(actor, storage, models, 0, version=3)
    ing, m = _ingest(spec)
    data = chunk.encode()
    assert ing.accept(data, version=4)[1] == 1            # lag 1 == max: accepted
    assert ing.accept(data, version=5) is None            # lag 2: dropped
    assert ing.accept(data, version=2) is None            # from a version this learner never had
    assert ing.accept(data, version=4) is None            # the same chunk delivered again: never counted twice
    assert ing.stale_counts["duplicate"] == 1
    ing.stale_counts["duplicate"] = 0
    assert ing.stale_counts == {"dropped": 2, "corrected": 0, "other_epoch": 0, "duplicate": 0}
    assert _sample(m, "saavn_learner_stale_chunks_total", action="dropped") == 2
    assert _sample(m, "saavn_learner_steps_received_total") == T * K


def test_chunks_of_another_learner_epoch_are_never_used():
    """After a learner restart (epoch + 1) a chunk sampled by the previous life's weights is dropped and counted,
    even when its version number is within the lag bound of the new life's."""
    venv, models, actor, storage, spec = _setup()
    _, chunk = _roll(actor, storage, models, 0, version=3)
    chunk.policy_epoch = 1
    ing, m = _ingest(spec)
    data = chunk.encode()
    assert ing.accept(data, version=3, epoch=1)[1] == 0
    assert ing.accept(data, version=3, epoch=2) is None
    assert ing.stale_counts["other_epoch"] == 1
    assert _sample(m, "saavn_learner_stale_chunks_total", action="other_epoch") == 1


def test_stale_chunks_can_be_corrected_with_current_critics():
    venv, models, actor, storage, spec = _setup()
    _, chunk = _roll(actor, storage, models, 0, version=0)
    # a version later: the critics moved (perturb the value heads)
    with torch.no_grad():
        for p in models.agent.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ing, m = _ingest(spec, stale="correct",
                     correct=lambda c: revalue_chunk(c, models.agent, models.attacker))
    got, lag = ing.accept(chunk.encode(), version=5)
    assert lag == 5 and ing.stale_counts == {"dropped": 0, "corrected": 1, "other_epoch": 0, "duplicate": 0}
    assert _sample(m, "saavn_learner_stale_chunks_total", action="corrected") == 1
    assert not np.allclose(got.arrays["agent_value"], chunk.arrays["agent_value"])
    # the corrected values are the current critic on the chunk's own sequence (T+1 steps from hidden0)
    a = chunk.arrays
    masks = np.concatenate([a["masks"], (~a["dones"][-1:]).astype(np.float32)])
    with torch.no_grad():
        _, v, _ = models.agent({k: torch.from_numpy(np.array(x)) for k, x in chunk.obs.items()},
                               torch.from_numpy(np.array(a["agent_hidden0"])), torch.from_numpy(masks))
    assert np.allclose(got.arrays["agent_value"], v.numpy()[:T], atol=1e-6)
    assert np.allclose(got.arrays["agent_bootstrap"], v.numpy()[T], atol=1e-6)
    assert np.array_equal(got.arrays["agent_logp"], a["agent_logp"])  # behaviour log-probs are kept
    batch_from_chunks([got], models.learned)  # still assembles


def test_a_vtrace_chunk_of_the_current_weights_trains_as_a_fresh_one():
    """Replayed by the weights that sampled it, a chunk's weights are 1 and its log-probs and values are the logged
    ones: V-trace's advantages are GAE's (to float rounding)."""
    venv, models, actor, storage, spec = _setup()
    ref, chunk = _roll(actor, storage, models, 0)
    vt = vtrace_chunk(chunk, models.agent, models.attacker)
    learned = models.learned.numpy()                               # heads that are not learned log any value
    assert learned.any() and np.allclose(vt.arrays["agent_rho"], 1.0, atol=1e-4)
    assert np.allclose(vt.arrays["attacker_rho"][:, :, learned], 1.0, atol=1e-4)
    assert np.allclose(vt.arrays["agent_logp"], chunk.arrays["agent_logp"], atol=1e-4)
    cfg = PPOConfig()
    a, b = with_advantages(ref, cfg), with_advantages(batch_from_chunks([vt], models.learned), cfg)
    assert torch.allclose(a.agent_adv, b.agent_adv, atol=1e-3)
    assert torch.allclose(a.attacker_adv, b.attacker_adv, atol=1e-3)


def test_stale_chunks_can_be_corrected_by_vtrace_and_mix_with_fresh_ones():
    venv, models, actor, storage, spec = _setup()
    _, chunk = _roll(actor, storage, models, 0, version=0)
    _, fresh = _roll(actor, storage, models, 1, version=1)
    with torch.no_grad():                                          # a version later: the policy moved
        for p in list(models.agent.parameters()) + list(models.attacker.parameters()):
            p.add_(0.1 * torch.randn_like(p))
    ing, m = _ingest(spec, stale="vtrace", max_lag=0,
                     correct=lambda c: vtrace_chunk(c, models.agent, models.attacker))
    got, lag = ing.accept(chunk.encode(), version=1)
    assert lag == 1 and ing.stale_counts["corrected"] == 1
    rho = got.arrays["agent_rho"]
    assert rho.dtype == np.float32 and (rho <= 1.0).all() and (rho < 0.999).any()
    # the new old-policy is today's: PPO's ratio starts at 1; the weight is today's over the behaviour's
    a = got.arrays
    masks = torch.from_numpy(np.concatenate([a["masks"], (~a["dones"][-1:]).astype(np.float32)]))
    with torch.no_grad():
        logits, _, _ = models.agent({k: torch.from_numpy(np.array(x)) for k, x in chunk.obs.items()},
                                    torch.from_numpy(np.array(a["agent_hidden0"])), masks)
    today = torch.distributions.Categorical(logits=logits[:T]).log_prob(torch.from_numpy(a["agent_action"]))
    assert np.allclose(a["agent_logp"], today.numpy(), atol=1e-5)
    assert np.allclose(rho, np.minimum(1.0, np.exp(today.numpy() - chunk.arrays["agent_logp"])), atol=1e-5)
    batch = batch_from_chunks([got, fresh], models.learned)       # a fresh chunk's steps weigh 1
    assert batch.agent_rho.shape == (T, 2 * K) and torch.equal(batch.agent_rho[:, K:], torch.ones(T, K))
    assert batch.attacker_rho.shape == batch.attacker_logp.shape
    PPOLearner(models.agent, models.attacker, PPOConfig(epochs=1, num_minibatches=2)).update(batch)


def test_rejections_by_reason_and_queue_drops_are_counted():
    venv, models, actor, storage, spec = _setup()
    _, chunk = _roll(actor, storage, models, 0)
    ing, m = _ingest(spec, maxsize=2)
    assert ing.accept(b"\x00garbage", 0) is None
    other = dataclasses.replace(chunk, run_id="r2")
    assert ing.accept(other.encode(), 0) is None
    short = dataclasses.replace(chunk, arrays={**chunk.arrays, "rewards": chunk.arrays["rewards"][:-1]})
    assert ing.accept(short.encode(), 0) is None
    assert ing.rejected == {"malformed": 1, "run_id": 1, "shape": 1}
    assert _sample(m, "saavn_learner_chunks_rejected_total", reason="run_id") == 1
    for _ in range(3):  # the bus callback never blocks: the third payload is dropped and counted
        ing.on_payload("saavn/r1/chunks/w1", chunk.encode())
    assert ing.dropped == 1 and _sample(m, "saavn_learner_queue_dropped_total") == 1
    assert _sample(m, "saavn_learner_queue_depth_chunks") == 2
    assert ing.next_chunk(0, 0.1)[0].seq == 0


def test_forged_rewards_beyond_the_reward_definition_are_rejected_and_counted():
    """A chunk posing as a worker with rewards of 1e9 (a hostile peer's) never reaches the update."""
    venv, models, actor, storage, _ = _setup()
    bound = reward_bound(EnvConfig(), grid_size=1.0)
    assert 11.0 < bound < 11.2  # success 10 + one 1 m cell of progress + the slack 0.01, and a float32 margin
    spec = chunk_spec(venv.obs_spec, venv.head_sizes, venv.num_attackers, T, 64, reward_bound=bound)
    _, chunk = _roll(actor, storage, models, 0)
    assert np.abs(chunk.arrays["rewards"]).max() <= bound  # what the env really gives passes
    ing, m = _ingest(spec)
    assert ing.accept(chunk.encode(), 0) is not None
    forged = dataclasses.replace(chunk, arrays={**chunk.arrays, "rewards": chunk.arrays["rewards"] * 0 + 1e9})
    assert ing.accept(forged.encode(), 0) is None
    assert ing.rejected == {"value_range": 1}
    assert _sample(m, "saavn_learner_chunks_rejected_total", reason="value_range") == 1


def test_worker_roster_drops_a_worker_when_its_token_is_withdrawn_and_ignores_its_late_heartbeat():
    from saavn_common.bus import wire
    from saavn_common.telemetry import LearnerMetrics
    from services.learner.learner import WorkerRoster

    m = LearnerMetrics()
    roster = WorkerRoster(m, timeout_s=10.0)
    hb = wire.Heartbeat(run_id="r", role="sim_worker", id="w1", seq=0, status="running")
    roster.on_alive("w1", True)
    roster.on_heartbeat(hb, 0, 0)
    assert roster.refresh() == 1
    roster.on_alive("w1", False)  # kill -9: zenoh withdrew its token
    assert roster.alive == set() and _count(m.workers_lost) == 1
    roster.on_heartbeat(hb, 0, 0)  # a heartbeat that was in flight
    assert roster.refresh() == 0
    roster.on_alive("w1", True)  # the same id back with a new session
    roster.on_heartbeat(hb, 0, 0)
    assert roster.refresh() == 1


def _count(metric) -> float:
    return sum(s.value for fam in metric.collect() for s in fam.samples if s.name.endswith("_total"))
