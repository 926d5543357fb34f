"""TorchRL policies of the reference agents, reading and writing the env's tensordict."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.control import ReactiveAgent
from envs.scenarios import FAMILIES, layout
from envs.sim import Simulator


class ReactivePolicy(TensorDictModuleBase):
    """:class:`ReactiveAgent` as a policy: reads ``ego``, ``exo_pos``, ``exo_visible``,
    ``exo_hist``, ``exo_hist_visible`` and ``layout_id``; writes ``acc`` and ``steer``."""

    def __init__(self, sim: Simulator | None = None) -> None:
        super().__init__()
        self.in_keys = [
            "ego",
            "exo_pos",
            "exo_visible",
            "exo_hist",
            "exo_hist_visible",
            "layout_id",
        ]
        self.out_keys = ["acc", "steer"]
        self.agent = ReactiveAgent(sim or Simulator())
        names = list(FAMILIES)
        routes = [layout(n).route for n in names]
        p = max(len(r) for r in routes)
        self._routes = np.stack(
            [np.concatenate([r, np.repeat(r[-1:], p - len(r), 0)]) for r in routes]
        )

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        bs = td.batch_size
        ego = td["ego"].reshape(-1, td["ego"].shape[-1]).double().numpy()
        n = td["exo_pos"].shape[-2]
        pos = td["exo_pos"].reshape(-1, n, 2).double().numpy()
        vis = td["exo_visible"].reshape(-1, n).numpy()
        hist = td["exo_hist"].reshape(-1, *td["exo_hist"].shape[-3:]).double().numpy()
        hvis = td["exo_hist_visible"].reshape(-1, *td["exo_hist_visible"].shape[-2:]).numpy()
        prev = np.where(hvis[:, -2, :, None], hist[:, -2], np.nan)
        route = self._routes[td["layout_id"].reshape(-1).numpy()]
        acc, steer = self.agent.act_arrays(ego, route, pos, vis, prev)
        td.set("acc", torch.as_tensor(acc, dtype=torch.int64).reshape(bs))
        td.set("steer", torch.as_tensor(steer, dtype=torch.float32).reshape(*bs, 1))
        return td
