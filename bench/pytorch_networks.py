"""The shipped Phy-LDM networks in PyTorch, same shapes as
`cargo bench -p phytac-models --bench networks`, for the ratio to PyTorch.

VAE: 3x56x32 -> 8x14x8, channels 32/64/64, one residual block per level.
U-Net: [z_t, z_in, z_cdp] (24 channels) at 14x8, channels 32/64, a spatial
transformer (self-attention, cross-attention to 3 tokens of 64, GELU FF) after
every residual block, 4 heads, the global condition path. The condition
embedder (mass and command MLPs, texture table: 8,896 parameters in Rust) is
left out: its tokens are given, as random tensors.

Run (CPU, 2 threads): /tmp/torchenv/bin/python bench/pytorch_networks.py
PyTorch from PyPI: python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch==2.15.0
"""
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(2)
G = 8


def gn(c):
    return nn.GroupNorm(min(G, c), c, eps=1e-6)


class Res(nn.Module):
    def __init__(self, ci, co, emb=None):
        super().__init__()
        self.n1, self.c1 = gn(ci), nn.Conv2d(ci, co, 3, padding=1)
        self.e = nn.Linear(emb, co) if emb else None
        self.n2, self.c2 = gn(co), nn.Conv2d(co, co, 3, padding=1)
        self.skip = nn.Conv2d(ci, co, 1) if ci != co else None

    def forward(self, x, emb=None):
        h = self.c1(F.silu(self.n1(x)))
        if self.e is not None and emb is not None:
            h = h + self.e(F.silu(emb))[:, :, None, None]
        h = self.c2(F.silu(self.n2(h)))
        return h + (self.skip(x) if self.skip is not None else x)


class Attn(nn.Module):
    def __init__(self, d, cd, heads):
        super().__init__()
        self.q, self.k, self.v = nn.Linear(d, d, bias=False), nn.Linear(cd, d, bias=False), nn.Linear(cd, d, bias=False)
        self.o, self.h = nn.Linear(d, d), heads

    def forward(self, x, ctx=None):
        ctx = x if ctx is None else ctx
        b, n, d = x.shape
        sp = lambda t: t.view(b, -1, self.h, d // self.h).transpose(1, 2)
        q, k, v = sp(self.q(x)), sp(self.k(ctx)), sp(self.v(ctx))
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // self.h), -1)
        return self.o((a @ v).transpose(1, 2).reshape(b, n, d))


class ST(nn.Module):
    def __init__(self, c, cd, heads):
        super().__init__()
        self.n, self.pi = gn(c), nn.Linear(c, c)
        self.l1, self.a1 = nn.LayerNorm(c), Attn(c, c, heads)
        self.l2, self.a2 = nn.LayerNorm(c), Attn(c, cd, heads)
        self.l3, self.f1, self.f2 = nn.LayerNorm(c), nn.Linear(c, 4 * c), nn.Linear(4 * c, c)
        self.po = nn.Linear(c, c)

    def forward(self, x, ctx):
        b, c, h, w = x.shape
        t = self.pi(self.n(x).flatten(2).transpose(1, 2))
        t = t + self.a1(self.l1(t))
        t = t + self.a2(self.l2(t), ctx)
        t = t + self.f2(F.gelu(self.f1(self.l3(t)), approximate="tanh"))
        return x + self.po(t).transpose(1, 2).view(b, c, h, w)


class VAE(nn.Module):
    def __init__(self, ch=(32, 64, 64), zc=8):
        super().__init__()
        self.ci = nn.Conv2d(3, ch[0], 3, padding=1)
        self.eb, self.ed, c = nn.ModuleList(), nn.ModuleList(), ch[0]
        for i, co in enumerate(ch):
            self.eb.append(Res(c, co)); c = co
            if i + 1 < len(ch): self.ed.append(nn.Conv2d(c, c, 3, stride=2, padding=1))
        self.em, self.en, self.eo = Res(c, c), gn(c), nn.Conv2d(c, 2 * zc, 3, padding=1)
        rc = list(reversed(ch))
        self.di, self.dm = nn.Conv2d(zc, rc[0], 3, padding=1), Res(rc[0], rc[0])
        self.db, self.du, c = nn.ModuleList(), nn.ModuleList(), rc[0]
        for i, co in enumerate(rc):
            self.db.append(Res(c, co)); c = co
            if i + 1 < len(rc): self.du.append(nn.Conv2d(c, c, 3, padding=1))
        self.dn, self.do = gn(c), nn.Conv2d(c, 3, 3, padding=1)

    def encode(self, x):
        h = self.ci(x)
        for i, b in enumerate(self.eb):
            h = b(h)
            if i < len(self.ed): h = self.ed[i](h)
        h = self.eo(F.silu(self.en(self.em(h))))
        return h.chunk(2, 1)

    def decode(self, z):
        h = self.dm(self.di(z))
        for i, b in enumerate(self.db):
            h = b(h)
            if i < len(self.du): h = self.du[i](F.interpolate(h, scale_factor=2, mode="nearest"))
        return self.do(F.silu(self.dn(h)))


class UNet(nn.Module):
    def __init__(self, zc=8, ch=(32, 64), cd=64, heads=4, td=64):
        super().__init__()
        te = 4 * td
        self.td, self.t1, self.t2 = td, nn.Linear(td, te), nn.Linear(te, te)
        # The global condition path (UNetConfig.global_condition): the three
        # condition tokens, flattened, added to the timestep embedding.
        self.cp = nn.Linear(3 * cd, te)
        self.ci = nn.Conv2d(3 * zc, ch[0], 3, padding=1)
        self.down, self.ds, skips, c = nn.ModuleList(), nn.ModuleList(), [], ch[0]
        for i, co in enumerate(ch):
            self.down.append(nn.ModuleList([Res(c, co, te), ST(co, cd, heads)])); c = co; skips.append(c)
            if i + 1 < len(ch): self.ds.append(nn.Conv2d(c, c, 3, stride=2, padding=1))
        self.m1, self.ma, self.m2 = Res(c, c, te), ST(c, cd, heads), Res(c, c, te)
        self.up, self.us = nn.ModuleList(), nn.ModuleList()
        for i, co in enumerate(reversed(ch)):
            self.up.append(nn.ModuleList([Res(c + skips.pop(), co, te), ST(co, cd, heads)])); c = co
            if i + 1 < len(ch): self.us.append(nn.Conv2d(c, c, 3, padding=1))
        self.no, self.co = gn(c), nn.Conv2d(c, zc, 3, padding=1)

    def forward(self, zt, t, zin, zcdp, ctx):
        half = self.td // 2
        f = torch.exp(-math.log(10000) * torch.arange(half) / half)
        a = t[:, None] * f[None]
        e = self.t2(F.silu(self.t1(torch.cat([a.sin(), a.cos()], 1)))) + self.cp(ctx.flatten(1))
        h, skips = self.ci(torch.cat([zt, zin, zcdp], 1)), []
        for i, (r, s) in enumerate(self.down):
            h = s(r(h, e), ctx); skips.append(h)
            if i < len(self.ds): h = self.ds[i](h)
        h = self.m2(self.ma(self.m1(h, e), ctx), e)
        for i, (r, s) in enumerate(self.up):
            h = s(r(torch.cat([h, skips.pop()], 1), e), ctx)
            if i < len(self.us): h = self.us[i](F.interpolate(h, size=skips[-1].shape[-2:], mode="nearest"))
        return self.co(F.silu(self.no(h)))


def med(f, reps=9):
    f()
    ts = []
    for _ in range(reps):
        s = time.perf_counter(); f(); ts.append((time.perf_counter() - s) * 1e3)
    return statistics.median(ts)


def main():
    torch.manual_seed(0)
    vae, unet = VAE(), UNet()
    print(f"VAE {sum(p.numel() for p in vae.parameters())} parameters, "
          f"U-Net {sum(p.numel() for p in unet.parameters())} parameters, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    x16, eps = torch.randn(16, 3, 56, 32) * 0.5, torch.randn(16, 8, 14, 8)

    def vae_train():
        m, lv = vae.encode(x16)
        r = vae.decode(m + (0.5 * lv).exp() * eps)
        ((r - x16).abs().mean() + 0.5 * (m ** 2 + lv.exp() - 1 - lv).mean()).backward()

    rows = [("VAE train step b16", med(vae_train))]
    with torch.no_grad():
        rows.append(("VAE encode b1", med(lambda: vae.encode(x16[:1]), 27)))
        rows.append(("VAE decode b1", med(lambda: vae.decode(eps[:1]), 27)))
        for b in (1, 8, 16):
            z, t, ctx = torch.randn(b, 8, 14, 8), torch.full((b,), 500.0), torch.randn(b, 3, 64)
            rows.append((f"U-Net forward b{b}", med(lambda: unet(z, t, z, z, ctx), 18)))
    for b in (16, 32):
        z, t, ctx = torch.randn(b, 8, 14, 8), torch.full((b,), 500.0), torch.randn(b, 3, 64)
        rows.append((f"U-Net train step b{b}", med(lambda: ((unet(z, t, z, z, ctx) - z) ** 2).mean().backward())))
    for name, ms in rows:
        print(f"{name:<28} {ms:>9.2f} ms")


if __name__ == "__main__":
    main()
