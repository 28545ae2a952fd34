#!/usr/bin/env python3
"""The five `safepix bench learner` workloads, built in PyTorch from the
spec's figures (../shared/spec/ls3.md, safe-slac.md, benchmarks.md), so the
two implementations can be timed side by side on one machine.

Written for this project (no reference code copied). Each workload mirrors
the Rust one step for step: the same layers and sizes, the same losses, the
same optimizer calls, the loss read back to the host (the Rust step returns
it as an f32). Weights are untrained; the content of the inputs does not
change the cost.

    reference.py --workload ls3-vae --threads 2 --reps 3 [--batch 256]

prints one JSON line: {"workload", "ms_per_update", "reps", "threads",
"torch", "params"}; the time is the median of `reps` timed calls after one
warm-up call, as `safepix bench learner` reports it.
"""

import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def median_ms(reps, f):
    f()
    times = []
    for _ in range(max(reps, 1)):
        t0 = time.perf_counter()
        f()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2]


def mlp(sizes, act):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------- LS³ ----


class Ls3Encoder(nn.Module):
    def __init__(self, channels=3, latent=32):
        super().__init__()
        self.convs = nn.ModuleList(
            [
                nn.Conv2d(channels, 32, 4, stride=2),
                nn.Conv2d(32, 64, 4, stride=3),
                nn.Conv2d(64, 128, 4, stride=2),
                nn.Conv2d(128, 256, 4, stride=2),
            ]
        )
        self.mu = nn.Linear(256, latent)
        self.log_std = nn.Linear(256, latent)

    def forward(self, x):
        h = x
        for c in self.convs:
            h = F.relu(c(h))  # 31, 10, 4, 1
        h = h.flatten(1)
        return self.mu(h), self.log_std(h)


class Ls3Decoder(nn.Module):
    def __init__(self, channels=3, latent=32):
        super().__init__()
        self.fc = nn.Linear(latent, 256)
        self.deconvs = nn.ModuleList(
            [
                nn.ConvTranspose2d(256, 128, 5, stride=2),
                nn.ConvTranspose2d(128, 64, 5, stride=2),
                nn.ConvTranspose2d(64, 32, 6, stride=2),
                nn.ConvTranspose2d(32, channels, 6, stride=2),
            ]
        )

    def forward(self, z):
        h = F.relu(self.fc(z)).view(-1, 256, 1, 1)
        for i, d in enumerate(self.deconvs):
            h = d(h)  # 5, 13, 30, 64
            if i < len(self.deconvs) - 1:
                h = F.relu(h)
        return h


def ls3_vae(args):
    batch = args.batch or 256
    enc, dec = Ls3Encoder(), Ls3Decoder()
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=1e-4, eps=1e-8)
    x = torch.rand(batch, 3, 64, 64)

    def step():
        mu, log_std = enc(x)
        z = mu + log_std.exp() * torch.randn_like(mu)
        recon = dec(z)
        mse = (recon - x).pow(2).mean()
        kl = 0.5 * (mu.pow(2) + (2 * log_std).exp() - 2 * log_std - 1).sum() / batch
        loss = mse + 1e-6 * kl
        loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return median_ms(args.reps, step), {"batch": batch}


def ls3_cem(args):
    pop, particles, horizon, iters = args.population, args.particles, args.horizon, args.iterations
    latent, adim, elites = 32, 2, max(pop // 10, 1)
    dynamics = [mlp([latent + adim, 128, 128, 2 * latent], nn.ReLU) for _ in range(5)]
    heads = {k: mlp([latent, 200, 200, 200, 1], nn.ReLU) for k in ("value", "goal", "constraint", "safe")}
    z0 = torch.randn(latent)
    gen = torch.Generator().manual_seed(0)

    @torch.no_grad()
    def plan():
        mean = torch.zeros(horizon, adim)
        std = torch.zeros(horizon, adim)
        best = None
        rows = pop * particles
        for it in range(iters):
            if it == 0:
                cand = torch.rand(pop, horizon, adim, generator=gen) * 2 - 1
            else:
                cand = (mean + std * torch.randn(pop, horizon, adim, generator=gen)).clamp(-1, 1)
            z = z0.expand(rows, latent).clone()
            goal = torch.zeros(rows, 1)
            cmax = None
            for t in range(horizon):
                a = cand[:, t].repeat_interleave(particles, 0)  # [rows, 2]
                member = int(torch.randint(0, 5, (1,), generator=gen))
                out = dynamics[member](torch.cat([z, a], 1))
                mu, log_std = out.chunk(2, 1)
                z = z + mu + log_std.clamp(-10, 2).exp() * torch.randn_like(mu)
                goal = goal + torch.sigmoid(heads["goal"](z))
                c = torch.sigmoid(heads["constraint"](z))
                cmax = c if cmax is None else torch.maximum(cmax, c)
            value = heads["value"](z).view(pop, particles).mean(1)
            safe = torch.sigmoid(heads["safe"](z)).view(pop, particles).mean(1)
            g = goal.view(pop, particles).mean(1)
            cm = cmax.view(pop, particles).max(1).values
            score = value + g - 1e6 * (cm > 1.0).float() - 0.0 * safe
            order = torch.argsort(score, descending=True, stable=True)
            top = cand[order[:elites]]
            if best is None or score[order[0]] > best[1]:
                best = (cand[order[0]].clone(), float(score[order[0]]))
            mean, std = top.mean(0), top.std(0, unbiased=False)
        return best

    params = {"population": pop, "particles": particles, "horizon": horizon, "iterations": iters}
    return median_ms(args.reps, plan), params


# ----------------------------------------------------------- Safe SLAC ----

Z1, Z2, FEAT, HID, CH = 32, 200, 200, 256, 32


def xavier(m):
    for p in m.modules():
        if isinstance(p, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.xavier_uniform_(p.weight)
            nn.init.zeros_(p.bias)
    return m


class Gaussian(nn.Module):
    def __init__(self, inp, out):
        super().__init__()
        self.net = mlp([inp, HID, HID, 2 * out], nn.ELU)

    def forward(self, x):
        mean, raw = self.net(x).chunk(2, 1)
        return mean, F.softplus(raw) + 1e-5


class SlacEncoder(nn.Module):
    def __init__(self):
        super().__init__()
        c = CH
        self.net = nn.Sequential(
            nn.Conv2d(3, c, 5, 2, 2), nn.ELU(),
            nn.Conv2d(c, 2 * c, 3, 2, 1), nn.ELU(),
            nn.Conv2d(2 * c, 4 * c, 3, 2, 1), nn.ELU(),
            nn.Conv2d(4 * c, 8 * c, 3, 2, 1), nn.ELU(),
            nn.Conv2d(8 * c, FEAT, 4, 1, 0), nn.ELU(),
        )

    def forward(self, x):
        return self.net(x).flatten(1)


class SlacDecoder(nn.Module):
    def __init__(self):
        super().__init__()
        c, z = CH, Z1 + Z2
        self.net = nn.Sequential(
            nn.ConvTranspose2d(z, 8 * c, 4), nn.LeakyReLU(0.2),
            nn.ConvTranspose2d(8 * c, 4 * c, 3, 2, 1, 1), nn.LeakyReLU(0.2),
            nn.ConvTranspose2d(4 * c, 2 * c, 3, 2, 1, 1), nn.LeakyReLU(0.2),
            nn.ConvTranspose2d(2 * c, c, 3, 2, 1, 1), nn.LeakyReLU(0.2),
            nn.ConvTranspose2d(c, 3, 5, 2, 2, 1),
        )

    def forward(self, z):
        return self.net(z.view(z.shape[0], -1, 1, 1))


class LatentModel(nn.Module):
    def __init__(self, a=2):
        super().__init__()
        z = Z1 + Z2
        self.encoder = SlacEncoder()
        self.decoder = SlacDecoder()
        self.z2_first = Gaussian(Z1, Z2)
        self.z1_prior = Gaussian(Z2 + a, Z1)
        self.z2_next = Gaussian(Z1 + Z2 + a, Z2)
        self.z1_first_post = Gaussian(FEAT, Z1)
        self.z1_post = Gaussian(FEAT + Z2 + a, Z1)
        self.reward = Gaussian(2 * z + a, 1)
        self.cost = mlp([2 * z + a, HID, HID, 1], nn.ELU)
        xavier(self)


def sample(mean, std):
    return mean + std * torch.randn_like(mean)


def kl_diag(mq, sq, mp, sp):
    return (sp.log() - sq.log() + (sq.pow(2) + (mq - mp).pow(2)) / (2 * sp.pow(2)) - 0.5).sum(1)


def nll_sum(x, mean, std):
    d = x.shape[1]
    return (((x - mean) / std).pow(2) * 0.5 + std.log()).sum(1) + 0.5 * d * math.log(2 * math.pi)


def latent_loss(m, frames, actions, rewards, costs):
    b, t1 = frames.shape[:2]
    t = t1 - 1
    feats = m.encoder(frames.reshape(b * t1, 3, 64, 64)).view(b, t1, -1)
    mq, sq = m.z1_first_post(feats[:, 0])
    kl = kl_diag(mq, sq, torch.zeros_like(mq), torch.ones_like(sq))
    z1 = sample(mq, sq)
    z2 = sample(*m.z2_first(z1))
    zs = [torch.cat([z1, z2], 1)]
    for k in range(1, t1):
        a = actions[:, k - 1]
        mq, sq = m.z1_post(torch.cat([feats[:, k], z2, a], 1))
        mp, sp = m.z1_prior(torch.cat([z2, a], 1))
        kl = kl + kl_diag(mq, sq, mp, sp)
        z1 = sample(mq, sq)
        z2 = sample(*m.z2_next(torch.cat([z1, z2, a], 1)))
        zs.append(torch.cat([z1, z2], 1))
    z_all = torch.stack(zs, 1).reshape(b * t1, -1)
    recon = m.decoder(z_all).reshape(b, -1)
    # Fixed variance 0.4: a scaled squared error plus a constant (as the Rust side).
    d = recon.shape[1]
    image = (frames.reshape(b, -1) - recon).pow(2).sum(1) / (2 * 0.4) + 0.5 * d * math.log(2 * math.pi * 0.4)
    x = torch.stack([torch.cat([zs[k], actions[:, k], zs[k + 1]], 1) for k in range(t)], 1).reshape(b * t, -1)
    rm, rs = m.reward(x)
    reward = nll_sum(rewards, rm.view(b, t), rs.view(b, t))
    hit = (costs > 0).float().reshape(b * t, 1)
    logits = m.cost(x)
    cost = -(hit * F.logsigmoid(logits) * 100.0 + (1 - hit) * F.logsigmoid(-logits)).view(b, t).sum(1)
    return kl.mean() + image.mean() + reward.mean() + 30.0 * cost.mean()


def windows(batch, frames):
    t = frames - 1
    return (
        torch.rand(batch, frames, 3, 64, 64),
        torch.rand(batch, t, 2) * 2 - 1,
        torch.rand(batch, t) * 2 - 1,
        torch.rand(batch, t),
    )


def slac_latent(args):
    batch, frames = args.batch or 32, args.frames
    m = LatentModel()
    opt = torch.optim.Adam(m.parameters(), lr=1e-4)
    w = windows(batch, frames)

    def step():
        loss = latent_loss(m, *w)
        loss.item()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.parameters(), 40.0)
        opt.step()

    return median_ms(args.reps, step), {"batch": batch, "frames": frames}


class Actor(nn.Module):
    def __init__(self, a=2):
        super().__init__()
        self.net = mlp([Z1 + Z2, HID, HID, 2 * a], lambda: nn.LeakyReLU(0.2))
        xavier(self)

    def sample(self, z):
        mean, log_std = self.net(z).chunk(2, 1)
        log_std = log_std.clamp(-20, 2)
        u = sample(mean, log_std.exp())
        gauss = ((((u - mean) / log_std.exp()).pow(2) * -0.5 - log_std).sum(1)
                 - 0.5 * u.shape[1] * math.log(2 * math.pi))
        corr = (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(1)
        return torch.tanh(u), gauss - corr


class Critic(nn.Module):
    def __init__(self, a=2):
        super().__init__()
        self.net = mlp([Z1 + Z2 + a, HID, HID, 1], lambda: nn.LeakyReLU(0.2))
        xavier(self)

    def forward(self, z, a):
        return self.net(torch.cat([z, a], 1))


@torch.no_grad()
def last_latents(m, frames, actions):
    b, t1 = frames.shape[:2]
    f = m.encoder(frames.reshape(b * t1, 3, 64, 64)).view(b, t1, -1)
    z1 = sample(*m.z1_first_post(f[:, 0]))
    z2 = sample(*m.z2_first(z1))
    prev = last = torch.cat([z1, z2], 1)
    for k in range(1, t1):
        a = actions[:, k - 1]
        z1 = sample(*m.z1_post(torch.cat([f[:, k], z2, a], 1)))
        z2 = sample(*m.z2_next(torch.cat([z1, z2, a], 1)))
        prev, last = last, torch.cat([z1, z2], 1)
    return prev, last


def polyak(target, online, tau):
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters()):
            t.mul_(1 - tau).add_(o, alpha=tau)


def slac_sac(args):
    batch, frames = args.batch or 64, args.frames
    m = LatentModel()
    actor, q1, q2, safety = Actor(), Critic(), Critic(), Critic()
    q1t, q2t, st = Critic(), Critic(), Critic()
    log_alpha = torch.tensor([math.log(4e-3)], requires_grad=True)
    critic_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=2e-4)
    safety_opt = torch.optim.Adam(safety.parameters(), lr=2e-4)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=2e-4)
    alpha_opt = torch.optim.Adam([log_alpha], lr=2e-4)
    frames_, actions, rewards, costs = windows(batch, frames)
    lam = 0.02

    def step():
        z, z_next = last_latents(m, frames_, actions)
        a = actions[:, -1]
        r, c = rewards[:, -1:], costs[:, -1:]
        alpha = float(log_alpha.detach().exp())
        with torch.no_grad():
            a_next, logp_next = actor.sample(z_next)
            q_next = torch.min(q1t(z_next, a_next), q2t(z_next, a_next))
            y = r + 0.99 * (q_next - alpha * logp_next.unsqueeze(1))
            y_c = c + 0.995 * st(z_next, a_next)
        critic_loss = 0.5 * (q1(z, a) - y).pow(2).mean() + 0.5 * (q2(z, a) - y).pow(2).mean()
        safety_loss = 0.5 * (safety(z, a) - y_c).pow(2).mean()
        a_new, logp = actor.sample(z)
        q_new = torch.min(q1(z, a_new), q2(z, a_new))
        actor_loss = (alpha * logp.unsqueeze(1) - q_new + lam * safety(z, a_new)).mean()
        entropy = -logp.detach().mean()
        alpha_loss = -(log_alpha * (logp.detach() - 2.0)).mean()
        for v in (critic_loss, safety_loss, actor_loss, alpha_loss, entropy):
            v.item()
        # Every backward before any step (the critics' saved weights must not change under
        # the actor's graph); the actor's backward also reaches the critics, as in burn.
        for o in (critic_opt, safety_opt, actor_opt, alpha_opt):
            o.zero_grad()
        actor_loss.backward()
        for o in (critic_opt, safety_opt):
            o.zero_grad()
        critic_loss.backward()
        safety_loss.backward()
        alpha_loss.backward()
        torch.nn.utils.clip_grad_norm_(list(q1.parameters()) + list(q2.parameters()), 40.0)
        torch.nn.utils.clip_grad_norm_(safety.parameters(), 40.0)
        torch.nn.utils.clip_grad_norm_(actor.parameters(), 80.0)
        for o in (critic_opt, safety_opt, actor_opt, alpha_opt):
            o.step()
        polyak(q1t, q1, 0.005)
        polyak(q2t, q2, 0.005)
        polyak(st, safety, 0.005)

    return median_ms(args.reps, step), {"batch": batch, "frames": frames}


def slac_actor(args):
    m = LatentModel()
    actor = Actor()
    frame = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        z1 = sample(*m.z1_first_post(m.encoder(frame)))
        z2 = sample(*m.z2_first(z1))
    a = torch.zeros(1, 2)

    @torch.no_grad()
    def step():
        f = m.encoder(frame)
        z1 = sample(*m.z1_post(torch.cat([f, z2, a], 1)))
        z2n = sample(*m.z2_next(torch.cat([z1, z2, a], 1)))
        action, _ = actor.sample(torch.cat([z1, z2n], 1))
        action.numpy()

    return median_ms(max(args.reps, 20), step), {}


WORKLOADS = {
    "ls3-vae": ls3_vae,
    "ls3-cem": ls3_cem,
    "slac-latent": slac_latent,
    "slac-sac": slac_sac,
    "slac-actor": slac_actor,
}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workload", required=True, choices=sorted(WORKLOADS))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--batch", type=int)
    p.add_argument("--frames", type=int, default=11)
    p.add_argument("--population", type=int, default=1000)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--iterations", type=int, default=4)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ms, params = WORKLOADS[args.workload](args)
    print(json.dumps({
        "workload": args.workload,
        "ms_per_update": ms,
        "reps": args.reps,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "params": params,
    }))


if __name__ == "__main__":
    main()
