"""Does a trained speaker's first turn word follow the actions? On val_unseen (or ``--split``), mirror every move's
relative heading (sin -> -sin in the action encoding E_a, views untouched) and count how often the
greedy first turn word ("left" / "right", "slight" ignored) flips side.

    python bench/probe_turns.py speaker_follower:0 sas:0 sas:1     # variant:seed, from the repo root
    python bench/probe_turns.py --split val_seen sas:0 sas:1 sas:2  # decide on val_seen

Reads the trained checkpoints of the tree of the current configuration (``[dataset] root``). A
speaker whose decoder takes the turn side from the actions flips most of them; one that flips
almost none writes its turn words from something else (the language prior, the views).
"""
import collections
import sys

import torch

sys.path.insert(0, ".")  # the checkout whose tree is read

import tasks  # noqa: E402,F401  (registers the stages)
from model import train as model_train  # noqa: E402
from model.data import collate  # noqa: E402
from model.decode import decode_batch  # noqa: E402
from pipeline.evaluation.scoring.grounding import turns  # noqa: E402
from pipeline.language.nlp import r2r_tokenize  # noqa: E402
from tasks.generate import Generate, eval_data  # noqa: E402


def first_side(vocab, ids) -> str | None:
    t = [w.replace("slight_", "") for w in turns(r2r_tokenize(vocab.decode_text(ids)))[:1]]
    return t[0] if t and t[0] in ("left", "right") else None


def probe(variant: str, seed: int, split: str = "val_unseen") -> tuple[int, int]:
    """(paths whose first turn is left/right, of them those that flip with mirrored actions)."""
    g = Generate(variant=variant, seed=seed)
    model, vocab, mc = model_train.load_speaker(g.input_dirs()["model"] / "best.pt")
    model.eval()
    data = eval_data(g, mc)
    ds = data.dataset([split], vocab, split)
    idx = ds.first_item_per_path()
    sided = flipped = 0
    for s in range(0, len(idx), 32):
        b = collate([ds[int(i)] for i in idx[s:s + 32]])
        mirrored = dict(b)
        a = b["actions"].clone()
        a[..., 3] = -a[..., 3]  # E_a = [cos e, sin e, cos dh, sin dh]: the move to the other side
        mirrored["actions"] = a
        with torch.no_grad():
            out = decode_batch(model, b, "greedy", 80, 5, 1.0)
            out2 = decode_batch(model, mirrored, "greedy", 80, 5, 1.0)
        for x, y in zip(out, out2):
            sx, sy = first_side(vocab, x), first_side(vocab, y)
            if sx is not None:
                sided += 1
                flipped += sy is not None and sy != sx
    return sided, flipped


def main(argv: list[str]) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("speakers", nargs="+", help="variant:seed")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for variant, seed in ((a, int(b)) for a, b in (x.split(":") for x in args.speakers)):
        n, f = probe(variant, seed, args.split)
        print(f"{variant} seed {seed}: first turn left/right in {n} {args.split} paths; mirrored actions flip it "
              f"in {f} ({100 * f / max(n, 1):.0f} %)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
