# Stage the tree of an older commit for tools/device/speed_options.sh's "@DIR" sets:
#   bash tools/device/stage_ref.sh 41bd091   ->  .ab/41bd091 (ignored; carry it: about 4 MiB)
# The tree is `git archive` of that commit plus a COMMIT file naming it.
set -euo pipefail
ref=${1:?usage: stage_ref.sh <commit>}
full=$(git rev-parse --verify "$ref^{commit}")
dir=.ab/$ref
rm -rf "$dir" && mkdir -p "$dir"
git archive "$full" | tar x -C "$dir"
echo "$full" > "$dir/COMMIT"
echo "$dir: $(du -sh "$dir" | cut -f1), commit $full"
