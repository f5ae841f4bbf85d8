#!/bin/bash
# The 5-seed confirmation of the double-catcher study's best files (issue 10; README, "The double-catcher
# study"): table4's first two rows, (3,3) baseline and (3,3) A/A notice, with the study files in place of
# the tuned ones, one seed per target file, so that each seed's four jobs (two trainings, two evaluations
# on 1500 presets) finish together. The jobs are the ones table4 and fig8 would run if the study files
# win, so they move to results/full/jobs then. Run from a checkout's root:
#   bash results/pilots/double_catcher_confirmation/run.sh OUT SEED...
set -euo pipefail
out=$1; shift
here=$(dirname "$0")
exp=$out/experiments
rm -rf "$exp" && cp -r experiments "$exp"
cp "$exp/tuned/double_catcher_arm3_notice_study.toml" "$exp/tuned/double_catcher_arm3_notice.toml"
cp "$exp/tuned/double_catcher_arm3_baseline_study.toml" "$exp/tuned/double_catcher_arm3_baseline.toml"
mkdir -p "$out/jobs" && [ -d "$here/jobs" ] && cp -rn "$here/jobs/." "$out/jobs/"
python3 - "$exp" <<'PY'
import sys
from pathlib import Path
exp = Path(sys.argv[1])
text = (exp / "table4.toml").read_text()
head, *rows = text.split("[[rows]]")
for seed in range(5):
    full = head.replace("seeds = [0, 1, 2, 3, 4]\ntotal_steps = 5000000", f"seeds = [{seed}]\ntotal_steps = 5000000")
    assert full != head, "table4.toml's full preset changed: update this script"
    (exp / f"dc_s{seed}.toml").write_text(full + "".join("[[rows]]" + r for r in rows[:2]))
PY
for s in "$@"; do
  unn reproduce "$exp/dc_s$s.toml" --preset full --out "$out" --workers 1
done
