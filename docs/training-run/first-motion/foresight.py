"""Prototype: fly a blend of the model's motions and its anticipation head's guess."""
import sys, torch
from functools import partial
sys.path.insert(0, "/work/main")
from train import infer
from train.infer import DVGFormerDecoder, LearnedPolicy

class ForesightDecoder(DVGFormerDecoder):
    beta = 1.0
    def _feed(self, x, previous):
        if self.use_cache:
            hidden, self.cache = self.model.run(x, self.cache if self.cache is not None else infer.new_cache(), use_cache=True)
        else:
            self.tokens = x if self.tokens is None else torch.cat([self.tokens, x], 1)
            hidden, _ = self.model.run(self.tokens)
        self._last_hidden = hidden[:, -1]
        return self.model.predict(hidden[:, -1], previous)

    @torch.inference_mode()
    def step(self, position, quat, dino, depth):
        m, c = self.model, self.model.config
        prev = self.frames[-1]["motion"][:, -1] if self.frames else None
        hs = []
        orig = self._feed
        def feed(x, previous):
            out = orig(x, previous); hs.append(self._last_hidden); return out
        self._feed = feed
        out = super().step(position, quat, dino, depth)
        self._feed = orig
        # the <BoA> hidden is the first feed's; the anticipation base: the motion before this frame
        if prev is None:
            prev = torch.zeros_like(out[:, 0])
        guess = m.anticipation_head(hs[0]).float() + prev
        flown = (1 - self.beta) * out + self.beta * guess[:, None]
        K = c.motions_per_frame
        t = len(self.frames) - 1 - self.chunk_start
        if self.use_cache:
            self.cache.crop(-(K - 1))
            toks = torch.cat([m.partial_frame_tokens(t, motion=flown[:, k], k=k) for k in range(K - 1)], 1)
            _, self.cache = m.run(toks, self.cache, use_cache=True)
        else:
            raise NotImplementedError
        self.pending = m.partial_frame_tokens(t, motion=flown[:, K - 1], k=K - 1)
        self.frames[-1]["motion"] = flown
        return flown

def factory(beta, arg):
    p = LearnedPolicy.from_checkpoint(arg, kind="dvgformer")
    def make(normalizer, noise, fpv, use_cache):
        code = torch.full((len(noise),), infer.fpv_code(p.model, fpv), dtype=torch.long, device=noise.device)
        d = ForesightDecoder(p.model, normalizer, noise, code, use_cache)
        d.beta = beta
        return d
    p.model.make_decoder = make
    return p

from sim.evaluate import register_policy
for b in (0.25, 0.5, 1.0):
    register_policy(f"fore{int(b*100)}", partial(factory, b))
from app.cli import main
sys.exit(main(sys.argv[1:]))
