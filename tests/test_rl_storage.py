import numpy as np
import torch

from saavn_common.rl.config import PPOConfig
from saavn_common.rl.ppo import with_advantages
from saavn_common.rl.trajectory import RolloutStorage, batch_from_chunks, chunk_spec

from rl_helpers import random_batch, small_nets


def test_recurrent_minibatches_keep_whole_sequences_with_their_hidden_states():
    agent, attacker = small_nets()
    batch = with_advantages(random_batch(agent, attacker, T=5, B=4), PPOConfig())
    # tag each env column so we can check which hidden state travels with which sequence
    batch.agent_hidden0 = torch.arange(4, dtype=torch.float32)[:, None].expand(4, agent.hidden_size).clone()
    batch.obs["spectrogram"][:] = torch.arange(4, dtype=torch.float32).view(1, 4, 1, 1, 1)
    with torch.no_grad():
        full_logits, _, _ = agent(batch.obs, batch.agent_hidden0, batch.masks)
    seen = []
    for mb in batch.minibatches(2, recurrent=True, generator=torch.Generator().manual_seed(3)):
        assert mb.T == 5 and mb.B == 2
        cols = mb.obs["spectrogram"][0, :, 0, 0, 0].long()
        assert torch.equal(mb.agent_hidden0[:, 0].long(), cols)               # hidden state of the same env
        assert torch.equal(mb.masks, batch.masks[:, cols])                     # masks travel too
        assert torch.equal(mb.attacker_hidden0, batch.attacker_hidden0[cols])
        with torch.no_grad():
            logits, _, _ = agent(mb.obs, mb.agent_hidden0, mb.masks)
        assert torch.allclose(logits, full_logits[:, cols], atol=1e-6)        # same outputs as in the full batch
        seen += cols.tolist()
    assert sorted(seen) == [0, 1, 2, 3]


def test_feedforward_minibatches_shuffle_steps():
    T, B = 8, 3
    store = RolloutStorage(chunk_spec({"obs": ((2,), np.float32)}, {}, 0, T, hidden_size=0), B)
    store.reset(torch.zeros(B, 0))
    for t in range(T):
        o = {"obs": torch.full((B, 2), float(t))}
        store.insert(o, torch.ones(B), {"action": torch.zeros(B, dtype=torch.long), "logp": torch.zeros(B),
                                        "value": torch.zeros(B)}, np.ones(B), np.zeros(B, bool))
    store.finish({"obs": torch.zeros(B, 2)}, torch.zeros(B), None)
    batch = with_advantages(batch_from_chunks([store.chunk()]), PPOConfig())
    mbs = list(batch.minibatches(4, recurrent=False, generator=torch.Generator().manual_seed(0)))
    assert [mb.T for mb in mbs] == [1, 1, 1, 1] and sum(mb.B for mb in mbs) == T * B
    steps = torch.cat([mb.obs["obs"][0, :, 0] for mb in mbs])
    assert sorted(steps.tolist()) == sorted(float(t) for t in range(T) for _ in range(B))
    assert torch.allclose(torch.cat([mb.agent_adv[0] for mb in mbs]).sort().values,
                          batch.agent_adv.flatten().sort().values)


def test_every_rollout_gets_fresh_arrays_so_a_sent_chunk_is_never_overwritten():
    T, B = 2, 2
    store = RolloutStorage(chunk_spec({"obs": ((1,), np.float32)}, {}, 0, T, hidden_size=0), B)
    chunks = []
    for r in range(2):
        store.reset(torch.zeros(B, 0))
        for _ in range(T):
            store.insert({"obs": torch.full((B, 1), float(r))}, torch.ones(B),
                         {"action": torch.zeros(B, dtype=torch.long), "logp": torch.zeros(B), "value": torch.zeros(B)},
                         np.full(B, r), np.zeros(B, bool))
        store.finish({"obs": torch.zeros(B, 1)}, torch.zeros(B), None)
        chunks.append(store.chunk(seq=r))
    assert chunks[0].arrays["rewards"].max() == 0 and chunks[1].arrays["rewards"].min() == 1
    assert chunks[0].obs["obs"][:T].max() == 0.0


def test_batch_from_wire_chunks_is_usable_by_the_update():
    from saavn_common.bus.wire import TrajectoryChunk, decode, encode
    from saavn_common.rl.ppo import PPOLearner
    from rl_helpers import SPEC
    agent, _ = small_nets()
    spec = chunk_spec(SPEC, {}, 0, 4, agent.hidden_size)
    chunks = [decode(encode(TrajectoryChunk("r", "w", s, 0, *spec.example(2, seed=s))), spec=spec) for s in range(2)]
    batch = batch_from_chunks(chunks)
    assert isinstance(batch.obs["depth"], torch.Tensor) and batch.T == 4 and batch.B == 4
    stats = PPOLearner(agent, None, PPOConfig()).update(batch)
    assert np.isfinite(stats.loss) and set(stats.branches) == {"agent"}
