import numpy as np
import torch

from saavn_common.rl.config import PPOConfig
from saavn_common.rl.storage import Batch, RolloutStorage

from rl_helpers import random_batch, small_nets


def test_recurrent_minibatches_keep_whole_sequences_with_their_hidden_states():
    agent, attacker = small_nets()
    batch = random_batch(agent, attacker, T=5, B=4).with_advantages(PPOConfig())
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
    store = RolloutStorage(T, B, {"obs": ((2,), np.float32)}, agent_hidden=0)
    for t in range(T):
        o = {"obs": torch.full((B, 2), float(t))}
        store.insert(o, torch.ones(B), {"action": torch.zeros(B, dtype=torch.long), "logp": torch.zeros(B),
                                        "value": torch.zeros(B)}, torch.ones(B), torch.zeros(B, dtype=torch.bool))
    batch = store.batch(torch.zeros(B)).with_advantages(PPOConfig())
    mbs = list(batch.minibatches(4, recurrent=False, generator=torch.Generator().manual_seed(0)))
    assert [mb.T for mb in mbs] == [1, 1, 1, 1] and sum(mb.B for mb in mbs) == T * B
    steps = torch.cat([mb.obs["obs"][0, :, 0] for mb in mbs])
    assert sorted(steps.tolist()) == sorted(float(t) for t in range(T) for _ in range(B))
    assert torch.allclose(torch.cat([mb.agent_adv[0] for mb in mbs]).sort().values,
                          batch.agent_adv.flatten().sort().values)


def test_batch_from_numpy_arrays_is_usable_by_the_update():
    from saavn_common.rl.ppo import PPOLearner
    from rl_helpers import SPEC
    agent, _ = small_nets()
    T, B = 4, 2
    rng = np.random.default_rng(0)
    arrays = dict(obs={k: rng.random((T, B, *shape), dtype=np.float32) for k, (shape, _) in SPEC.items()},
                  masks=np.ones((T, B), np.float32), rewards=rng.standard_normal((T, B)).astype(np.float32),
                  dones=np.zeros((T, B), bool), agent_hidden0=np.zeros((B, agent.hidden_size), np.float32),
                  agent_action=rng.integers(0, 4, (T, B)), agent_logp=np.full((T, B), -np.log(4), np.float32),
                  agent_value=np.zeros((T, B), np.float32), agent_bootstrap=np.zeros(B, np.float32))
    batch = Batch.from_arrays(**arrays)
    assert isinstance(batch.obs["depth"], torch.Tensor) and batch.T == T and batch.B == B
    stats = PPOLearner(agent, None, PPOConfig()).update(batch)
    assert np.isfinite(stats["loss"]) and "pos/loss" not in stats
