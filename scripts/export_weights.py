"""Copy trained checkpoints into fusionmapping/weights/ in shippable form (fp16, no optimizer).

    python scripts/export_weights.py WORK_DIR fusionmapping/weights [REFINE_RUN]

WORK_DIR is scripts/train_weights.sh's work folder (depth-<variant>/ and the F_refine run
folder REFINE_RUN, default refine-ef2/; ``-`` keeps the F_refine checkpoint already in the output).
A depth run trained with ``--average-every`` ships its averaged weights (``checkpoints/average.pt``),
any other run its last step (``checkpoints/last.pt``).
"""

import sys
from pathlib import Path

from fusionmapping.checkpoint import export_for_release
from fusionmapping.checkpoint_paths import FUSION_VARIANTS, checkpoint_path
from fusionmapping.train.depth import AVERAGE_CHECKPOINT


def _depth_weights(checkpoints: Path) -> Path:
    average = checkpoints / AVERAGE_CHECKPOINT
    return average if average.is_file() else checkpoints / "last.pt"


def main() -> int:
    work, out = Path(sys.argv[1]), Path(sys.argv[2])
    refine_run = sys.argv[3] if len(sys.argv) > 3 else "refine-ef2"
    pairs = [(_depth_weights(work / f"depth-{v}" / "checkpoints"), checkpoint_path("depth", v, out)) for v in FUSION_VARIANTS]
    if refine_run != "-":  # "-": keep the F_refine already in OUT
        pairs.append((work / refine_run / "checkpoints" / "last.pt", checkpoint_path("refine", "ef2", out)))
    for src, dst in pairs:
        if not src.is_file():
            print(f"skip: {src} does not exist", file=sys.stderr)
            continue
        export_for_release(src, dst)
        print(f"{dst}  {dst.stat().st_size / 1e6:.1f} MB  (from {src})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
