"""An independent MATD3 / MADDPG for tests: one ``nn.Module`` and one ``torch.optim.Adam`` per
network and a Python loop over agents, written from issue 3's spec, not from flockrl's code.

Only flockrl's initial weights, its replay batches and its smoothing noise are taken from
flockrl (``tests/algos/test_oracle.py`` compares whole updates with it, weights included).
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def mlp(in_dim, out_dim, hidden, tanh):
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
              nn.Linear(hidden, out_dim)]
    if tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def linears(seq):
    return [m for m in seq if isinstance(m, nn.Linear)]


def load_from_stack(seq, stacked, s):
    """Copy stack s of a flockrl StackedMLP into an nn.Sequential (weight is transposed)."""
    with torch.no_grad():
        for lin, layer in zip(linears(seq), stacked.layers, strict=True):
            lin.weight.copy_(layer.weight[s].T)
            lin.bias.copy_(layer.bias[s, 0])


def max_diff_to_stack(seq, stacked, s):
    d = 0.0
    scale = 0.0
    for lin, layer in zip(linears(seq), stacked.layers, strict=True):
        d = max(d, (lin.weight.detach() - layer.weight[s].T.to(lin.weight.dtype)).abs().max().item())
        d = max(d, (lin.bias.detach() - layer.bias[s, 0].to(lin.bias.dtype)).abs().max().item())
        scale = max(scale, lin.weight.abs().max().item())
    return d


class Oracle:
    def __init__(self, learner, dtype=torch.float64):
        cfg = learner.config
        self.cfg, self.n, self.o, self.a = cfg, learner.n_agents, learner.obs_dim, learner.act_dim
        self.share = cfg.share_params
        self.own_first = getattr(cfg, "own_first", False)
        self.K = cfg.n_critics
        self.dtype = dtype
        n, o, a, h = self.n, self.o, self.a, cfg.num_units
        oh = n if self.share else 0
        G = 1 if self.share else n
        self.G = G
        self.actors = [mlp(o + oh, a, h, True).to(dtype) for _ in range(G)]
        self.critics = [[mlp(n * (o + a) + oh, 1, h, False).to(dtype) for _ in range(G)]
                        for _ in range(self.K)]  # critics[k][g]
        for g in range(G):
            load_from_stack(self.actors[g], learner.actor, g)
            for k in range(self.K):
                load_from_stack(self.critics[k][g], learner.critic, k * G + g)
        self.actors_t = [copy.deepcopy(m) for m in self.actors]
        self.critics_t = [[copy.deepcopy(m) for m in row] for row in self.critics]
        for g in range(G):
            load_from_stack(self.actors_t[g], learner.actor_target, g)
            for k in range(self.K):
                load_from_stack(self.critics_t[k][g], learner.critic_target, k * G + g)
        # one Adam per network (plain, non-fused)
        self.opt_a = [torch.optim.Adam(m.parameters(), lr=cfg.lr_actor) for m in self.actors]
        self.opt_c = [[torch.optim.Adam(m.parameters(), lr=cfg.lr_critic) for m in row]
                      for row in self.critics]
        self.n_updates = 0

    # ------------------------------------------------------------------ nets
    def _inp(self, x, i):
        if not self.share:
            return x
        oh = torch.zeros(x.shape[0], self.n, dtype=x.dtype)
        oh[:, i] = 1
        return torch.cat([x, oh], -1)

    def g(self, i):
        return 0 if self.share else i

    def actor(self, nets, j, o):
        return nets[self.g(j)](self._inp(o, j))

    def actor_pre(self, j, o):
        seq = self.actors[self.g(j)]
        return seq[:-1](self._inp(o, j))

    def joint(self, i, obs, act):
        """Agent i's critic input: ``obs (B, N, O)``, ``act (B, N, A)`` side by side, in agent
        order, or (own_first) agent i's first and then the others' in order; then its id."""
        if self.own_first:
            order = [i] + [j for j in range(self.n) if j != i]
            obs, act = obs[:, order], act[:, order]
        z = torch.cat([obs.reshape(obs.shape[0], -1), act.reshape(act.shape[0], -1)], -1)
        return self._inp(z, i)

    def critic(self, nets, k, i, obs, act):
        return nets[k][self.g(i)](self.joint(i, obs, act))[:, 0]

    def _clip(self, module):
        """The gradient-norm clip, one norm per network (each actor, each twin critic)."""
        torch.nn.utils.clip_grad_norm_(list(module.parameters()), self.cfg.grad_clip)

    # ---------------------------------------------------------------- update
    def update(self, batch, noise=None):
        """batch fields as flockrl's ReplaySample: obs (N,B,N,O), etc. ``noise``: the raw
        N(0,1)*std draw of shape (N_j, N_i*B, A) (flockrl's draw order), or None."""
        cfg, n, dt = self.cfg, self.n, self.dtype
        B = batch.rewards.shape[1]
        obs, act, rew = batch.obs.to(dt), batch.actions.to(dt), batch.rewards.to(dt)
        nobs, term, w = batch.next_obs.to(dt), batch.terminated.to(dt), batch.weights.to(dt)
        self.n_updates += 1
        out = {"critic_loss": [], "q_mean": [], "target_mean": [], "td_abs": [], "y": []}
        # critic step per agent (targets computed from target nets, unaffected by steps)
        ys = []
        with torch.no_grad():
            for i in range(n):
                anext = []
                for j in range(n):
                    aj = self.actor(self.actors_t, j, nobs[i, :, j])
                    if noise is not None and cfg.target_noise > 0:
                        eps = noise[j, i * B:(i + 1) * B].to(dt)
                        eps = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
                        aj = (aj + eps).clamp(-1, 1)
                    anext.append(aj)
                anext = torch.stack(anext, 1)
                qn = torch.stack([self.critic(self.critics_t, k, i, nobs[i], anext)
                                  for k in range(self.K)])
                y = rew[i] + cfg.gamma * (1 - term[i]) * qn.min(0).values
                ys.append(y)
        if self.share:
            for k in range(self.K):
                self.opt_c[k][0].zero_grad()
        for i in range(n):
            qs = [self.critic(self.critics, k, i, obs[i], act[i]) for k in range(self.K)]
            losses = [(w[i] * (q - ys[i]) ** 2).mean() for q in qs]
            out["critic_loss"].append(sum(l.detach() for l in losses))
            out["q_mean"].append(qs[0].detach().mean())
            out["target_mean"].append(ys[i].mean())
            out["td_abs"].append(torch.stack([(q.detach() - ys[i]).abs() for q in qs]).max(0).values)
            if self.share:
                for k in range(self.K):
                    losses[k].backward()
            else:
                for k in range(self.K):
                    self.opt_c[k][i].zero_grad()
                    losses[k].backward()
                    self._clip(self.critics[k][i])
                    self.opt_c[k][i].step()
        if self.share:
            for k in range(self.K):
                self._clip(self.critics[k][0])
                self.opt_c[k][0].step()
        updated = self.n_updates % cfg.policy_delay == 0
        out["actor_loss"] = None
        if updated:
            al = []
            if self.share:
                self.opt_a[0].zero_grad()
            for i in range(n):
                pre = self.actor_pre(i, obs[i, :, i])
                mu = torch.tanh(pre)
                acts = torch.cat([act[i, :, :i], mu[:, None], act[i, :, i + 1:]], 1)
                # critic 1 (k=0), its weights must not get grads: use functional call w/ detached
                crit = self.critics[0][self.g(i)]
                zz = self.joint(i, obs[i], acts)
                params = {k_: v.detach() for k_, v in crit.named_parameters()}
                q = torch.func.functional_call(crit, params, (zz,))[:, 0]
                loss = -q.mean() + cfg.action_reg * (pre ** 2).mean()
                al.append(loss.detach())
                if self.share:
                    loss.backward()
                else:
                    self.opt_a[i].zero_grad()
                    loss.backward()
                    self._clip(self.actors[i])
                    self.opt_a[i].step()
            if self.share:
                self._clip(self.actors[0])
                self.opt_a[0].step()
            out["actor_loss"] = torch.stack(al)
            with torch.no_grad():
                tau = cfg.tau
                for src, dst in [(self.actors, self.actors_t)] + \
                        [(self.critics[k], self.critics_t[k]) for k in range(self.K)]:
                    for m, mt in zip(src, dst):
                        for p, pt in zip(m.parameters(), mt.parameters()):
                            pt.mul_(1 - tau).add_(tau * p)
        res = {k: torch.stack(v) for k, v in out.items() if k not in ("actor_loss", "y")}
        res["actor_loss"] = out["actor_loss"]
        res["actor_updated"] = updated
        return res

    def param_diff(self, learner):
        d = {}
        G = self.G
        d["actor"] = max(max_diff_to_stack(self.actors[g], learner.actor, g) for g in range(G))
        d["actor_target"] = max(max_diff_to_stack(self.actors_t[g], learner.actor_target, g)
                                for g in range(G))
        d["critic"] = max(max_diff_to_stack(self.critics[k][g], learner.critic, k * G + g)
                          for k in range(self.K) for g in range(G))
        d["critic_target"] = max(max_diff_to_stack(self.critics_t[k][g], learner.critic_target,
                                                   k * G + g)
                                 for k in range(self.K) for g in range(G))
        return d


def draw_noise(learner, B):
    """The (N_j, N_i*B, A) N(0, std) tensor flockrl's next update will draw."""
    cfg = learner.config
    if cfg.target_noise == 0:
        return None
    gen = torch.Generator(learner.device)
    gen.set_state(learner.noise_generator.get_state())
    n = learner.n_agents
    return torch.randn((n, n * B, learner.act_dim), generator=gen) * cfg.target_noise
