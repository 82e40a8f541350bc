"""Is SAS's panoramic gate g_t = tanh(W [N(c_t) ; h^a_t]) alive? On up to 64 paths of a split,
print the gate's pre-activation (mean |value|, share beyond +-3, spread across steps), the spread
of the views' part W_c N(c) against the actions' part W_a h^a, and how many units' outputs vary.

    LUIGI_CONFIG_PATH=configs/r2r.cfg python bench/probe_gate.py sas:0 --split val_seen

Reads the trained checkpoint of the tree of the current configuration (``[dataset] root``).
A gate whose units all sit near +-1 passes nothing of the views, objects or rooms to the decoder.
"""
import argparse
import sys

import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model import train as model_train  # noqa: E402
from model.data import collate  # noqa: E402
from tasks.generate import Generate  # noqa: E402
from tasks.speaker import SpeakerData  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("speaker", help="variant:seed of a SAS-architecture speaker")
    ap.add_argument("--split", default="val_seen")
    ap.add_argument("--paths", type=int, default=64)
    args = ap.parse_args()
    variant, seed = args.speaker.split(":")
    torch.set_num_threads(1)
    g = Generate(variant=variant, seed=int(seed))
    model, vocab, mc = model_train.load_speaker(g.input_dirs()["model"] / "best.pt")
    model.eval()
    data = SpeakerData(g, use_pm=False, use_structural=mc.use_structural, use_semantic=mc.use_semantic or mc.use_room)
    ds = data.dataset([args.split], vocab, args.split)
    b = collate([ds[int(i)] for i in ds.first_item_per_path()[:args.paths]])
    pano = next(m for m in model.encoder.modules() if hasattr(m, "gate") and hasattr(m, "norm"))
    seen = {}
    hook = pano.gate.register_forward_hook(lambda m, i, o: seen.update(x=i[0].detach(), pre=o.detach()))
    with torch.no_grad():
        model.encoder.diagnostics(b)
    hook.remove()
    sm = b["step_mask"]
    x, pre = seen["x"][sm], seen["pre"][sm]
    W = pano.gate.weight.detach()
    nc = W.shape[0]  # LN(c) has the gate's output size (hidden); h^a follows it
    views, acts = x[:, :nc] @ W[:, :nc].T, x[:, nc:] @ W[:, nc:].T
    print(f"{args.speaker} on {args.split} ({int(sm.sum())} steps): pre-activation mean |.| {pre.abs().mean():.2f}, "
          f"beyond +-3 {100 * (pre.abs() > 3).float().mean():.0f} %, spread across steps {pre.std(0).mean():.3f} "
          f"(views' part {views.std(0).mean():.3f}, actions' part {acts.std(0).mean():.3f}); "
          f"units whose output varies by > 0.1: {100 * (torch.tanh(pre).std(0) > 0.1).float().mean():.0f} %")
    nc_ = x[:, :nc]  # the normed context the gate reads: a part common to every step saturates it
    print(f"normed context: |mean over steps| {nc_.mean(0).abs().mean():.3f}, spread across steps "
          f"{nc_.std(0).mean():.3f} (pano_norm={mc.pano_norm})")


if __name__ == "__main__":
    main()
