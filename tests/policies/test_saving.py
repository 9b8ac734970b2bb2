"""save_policy / load_policy: the same actions after a round trip, for every actor kind the methods train."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from c2l_rl import load_policy, save_policy
from c2l_rl.policies import make_history_actor
from c2l_rl.policies.networks import make_actor


@pytest.mark.parametrize("hidden, activation, history", [([], "relu", 1), ([16, 8], "tanh", 1), ([8], "elu", 3)])
def test_round_trip_gives_the_same_actions_and_facts(tmp_path, hidden, activation, history):
    torch.manual_seed(0)
    actor = make_history_actor(4, 2, history, {"hidden_sizes": hidden, "activation": activation})
    path = save_policy(actor, tmp_path / "sub" / "pi.pt", method="dml_il", env_name="HalfCheetahBullet", lag=2,
                       metadata={"train": {"steps": 10}})
    saved = load_policy(path)
    assert (saved.method, saved.env_name, saved.lag) == ("dml_il", "HalfCheetahBullet", 2)
    assert saved.architecture == {"obs_dim": 4, "action_dim": 2, "hidden_sizes": hidden, "activation": activation,
                                  "history": history}
    assert saved.metadata == {"train": {"steps": 10}}
    if history == 1:
        net, other, td = saved.actor, actor, TensorDict(observation=torch.randn(6, 4), batch_size=[6])
    else:  # a HistoryPolicy steps an env; its network reads the stacked window
        net, other = saved.actor.actor, actor.actor
        td = TensorDict(observation_history=torch.randn(6, 4 * history), batch_size=[6])
    torch.testing.assert_close(net(td.clone())["action"], other(td.clone())["action"], rtol=0, atol=0)
    assert not any(p.requires_grad for p in saved.actor.parameters())


def test_bad_inputs_fail_clearly(tmp_path):
    actor = make_actor(3, 1, {"hidden_sizes": [4]})
    with pytest.raises(ValueError, match="lag must be an integer"):
        save_policy(actor, tmp_path / "a.pt", lag=-1)
    with pytest.raises(ValueError, match="JSON"):
        save_policy(actor, tmp_path / "a.pt", metadata={"x": object()})
    with pytest.raises(ValueError, match="TensorDictModule or HistoryPolicy"):
        save_policy(nn.Linear(3, 1), tmp_path / "a.pt")
    with pytest.raises(FileNotFoundError, match="No saved policy"):
        load_policy(tmp_path / "missing.pt")
    torch.save(actor.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ValueError, match="bare state_dict"):
        load_policy(tmp_path / "bare.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a saved c2l_rl policy"):
        load_policy(tmp_path / "junk.pt")
