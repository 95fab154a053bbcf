"""Copy trained checkpoints into fusionmapping/weights/ in shippable form (fp16, no optimizer).

    python scripts/export_weights.py WORK_DIR fusionmapping/weights [REFINE_RUN] [--confidence-offset B]
    python scripts/export_weights.py WORK_DIR fusionmapping/weights REFINE_RUN --refine-only

WORK_DIR is scripts/train_weights.sh's work folder (depth-<variant>/ and the F_refine run
folder REFINE_RUN, default refine-ef2/; ``-`` keeps the F_refine checkpoint already in the output).
A depth run trained with ``--average-every`` ships its averaged weights (``checkpoints/average.pt``),
any other run its last step (``checkpoints/last.pt``). ``--confidence-offset`` sets the fused
variants' inference-time confidence shift (``DepthNetConfig.confidence_offset``, chosen on
``scripts/lodo.py``'s table) where their prior is ``confidence``.
"""

import argparse
import sys
from pathlib import Path

from fusionmapping.checkpoint import export_for_release, load_checkpoint
from fusionmapping.checkpoint_paths import FUSION_VARIANTS, checkpoint_path
from fusionmapping.train.depth import AVERAGE_CHECKPOINT


def _depth_weights(checkpoints: Path) -> Path:
    average = checkpoints / AVERAGE_CHECKPOINT
    return average if average.is_file() else checkpoints / "last.pt"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("refine_run", nargs="?", default="refine-ef2")
    ap.add_argument("--confidence-offset", type=float, default=None)
    ap.add_argument("--refine-only", action="store_true", help="export F_refine only (the F_est files stay)")
    args = ap.parse_args()
    pairs = [] if args.refine_only else [
        (_depth_weights(args.work / f"depth-{v}" / "checkpoints"), checkpoint_path("depth", v, args.out), v)
        for v in FUSION_VARIANTS]
    if args.refine_run != "-":  # "-": keep the F_refine already in OUT
        pairs.append((args.work / args.refine_run / "checkpoints" / "last.pt",
                      checkpoint_path("refine", "ef2", args.out), None))
    for src, dst, variant in pairs:
        if not src.is_file():
            print(f"skip: {src} does not exist", file=sys.stderr)
            continue
        inference = None
        if variant is not None and args.confidence_offset is not None:
            if load_checkpoint(src).model_config.get("prior") == "confidence":
                inference = {"confidence_offset": args.confidence_offset}
        export_for_release(src, dst, inference=inference)
        print(f"{dst}  {dst.stat().st_size / 1e6:.1f} MB  (from {src}{', ' + str(inference) if inference else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
