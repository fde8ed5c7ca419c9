#!/bin/bash
# Carry an unfinished reproduce run to another machine (or a later session) and resume it there.
#   tools/carry-run.sh pack RUN_DIR OUT_PREFIX     -> OUT_PREFIX.tar.xz.part-aa, -ab, ...
#   tools/carry-run.sh unpack OUT_PREFIX RUN_DIR   -> RUN_DIR as it was packed; then run the same
#                                                     reproduce command (paths.root=RUN_DIR) to resume
# Packed: everything the ledger and the jobs need to skip finished work and resume the rest
# (checkpoints, metrics, fingerprints, TensorBoard logs, the DDPG trainers' states). Left out: lock
# files; the trainer states of DDPG jobs whose every policy is written (a finished job never reads
# them again; a policy checkpoint holds the critic the adaptivity retraining starts from); and the
# generated synthetic drivers (data/<name>/dataset.parquet and drivers.csv beside the generator's
# config.json, which is packed), 18 MB at the paper's scale. The pack records their sha1
# (carry-data.sha1) and unpack writes them again from config.json with data_synth, then checks
# them: every job's fingerprint holds the data's hash, so drivers that came out otherwise would
# refit every job. They do come out otherwise on another CPU: numpy picks its SIMD kernels (exp,
# sin, ...) by CPU, and its AVX-512 ones round a few values differently in the last bit; so unpack
# tries numpy's default kernels and then its AVX2 ones (NPY_DISABLE_CPU_FEATURES, numpy >= 2.0
# names), and refuses, leaving nothing half done, if neither gives the packed bytes. The bytes also
# depend on the pandas and pyarrow that write them (the parquet file names both: pyarrow 27.0.0
# writes other bytes than 26.0.1), so the pack records those (carry-data.versions, read from the
# packed file) and a refusal names the ones to install where this Python's differ. Parts stay
# under 2 MB each (PART_SIZE), the largest file a repository takes here. Unpack needs the
# package's Python (PYTHON, default .venv/bin/python, run from the repository root: make setup);
# pack uses it to read the drivers' writers and packs without them where it cannot.
# The code must be the commit the run started with, or one that changed none of the files its jobs
# ran (each job's fingerprint names them; a changed one refits that job). It may be unpacked into
# any empty folder: the pipeline finds the jobs' checkpoints where the folder is now.
set -euo pipefail
cmd=${1:?pack or unpack}
case "$cmd" in
pack)
  run=${2:?RUN_DIR}; out=${3:?OUT_PREFIX}
  [ -d "$run" ] || { echo "error: $run: no such run folder" >&2; exit 2; }
  ls "$out".tar.xz.part-* >/dev/null 2>&1 && { echo "error: $out.tar.xz.part-* exist; remove them first" >&2; exit 2; }
  python=${PYTHON:-.venv/bin/python}
  exclude=$(mktemp)
  find "$run" -name '*.lock' -printf '%P\n' > "$exclude"
  # a DDPG job is finished when metrics.json is written (train writes it after every policy)
  for state in $(find "$run" -type d -name train_state); do
    job=$(dirname "$state")
    [ -f "$job/metrics.json" ] && realpath --relative-to="$run" "$state" >> "$exclude"
  done
  manifest=$(mktemp -d)
  for data in "$run"/data/*/; do
    # the generator's drivers (not its platoon runs, which unpack would not know how to write again)
    if [ -f "$data/dataset.parquet" ] && grep -qs '"aggressive_fraction"' "$data/config.json" &&
       ! grep -qs '"platoons"' "$data/config.json"; then
      rel=$(realpath --relative-to="$run" "$data")
      (cd "$run" && sha1sum "$rel"/*) >> "$manifest/carry-data.sha1"
      # the parquet bytes also name the pandas and pyarrow that wrote them: kept so that unpack can
      # say which to install where this machine's differ (numpy's version is the packing Python's)
      "$python" - "$data/dataset.parquet" "$rel" >> "$manifest/carry-data.versions" 2>/dev/null <<'PY' || true
import json, sys
import numpy, pyarrow.parquet as pq
meta = json.loads(pq.ParquetFile(sys.argv[1]).schema_arrow.metadata[b"pandas"])
print(sys.argv[2], f"pyarrow=={meta['creator']['version']}", f"pandas=={meta['pandas_version']}",
      f"numpy=={numpy.__version__}")
PY
      for f in dataset.parquet drivers.csv; do echo "$rel/$f" >> "$exclude"; done
    fi
  done
  mkdir -p "$(dirname "$out")"
  extra=()
  for f in carry-data.sha1 carry-data.versions; do [ -s "$manifest/$f" ] && extra+=(-C "$manifest" "$f"); done
  tar -C "$run" -X "$exclude" -cf - . "${extra[@]}" | xz -T0 -6 | split -b "${PART_SIZE:-1900k}" - "$out.tar.xz.part-"
  rm -rf "$exclude" "$manifest"
  ls -la "$out".tar.xz.part-*
  ;;
unpack)
  out=${2:?OUT_PREFIX}; run=${3:?RUN_DIR}
  ls "$out".tar.xz.part-* >/dev/null 2>&1 || { echo "error: no $out.tar.xz.part-* files" >&2; exit 2; }
  if [ -e "$run" ] && [ -n "$(ls -A "$run")" ]; then
    echo "error: $run exists and is not empty; unpack into a new folder" >&2; exit 2
  fi
  python=${PYTHON:-.venv/bin/python}
  # unpacked beside RUN_DIR first and moved into place once the drivers check out
  mkdir -p "$(dirname "$run")"; stage=$(mktemp -d "$(dirname "$(realpath -m "$run")")/.unpack-XXXXXX")
  trap 'rm -rf "$stage"' EXIT
  cat "$out".tar.xz.part-* | xz -d | tar -C "$stage" -xf -
  if [ -f "$stage/carry-data.sha1" ]; then
    "$python" -c 'import data_synth' 2>/dev/null ||
      { echo "error: $python cannot import data_synth: run make setup first, or set PYTHON" >&2; exit 2; }
    for rel in $(awk '{print $2}' "$stage/carry-data.sha1" | xargs -n1 dirname | sort -u); do
      args=$("$python" - "$stage/$rel/config.json" <<'PY'
import json, sys
c = json.load(open(sys.argv[1]))
keys = ("seed", "drivers", "periods", "calibration", "aggressive_fraction", "trip_seconds", "spread")
print(" ".join(f"--{k.replace('_', '-')} {c[k]}" for k in keys))
PY
)
      ok=
      for simd in "" "X86_V4 AVX512_ICL"; do
        echo "writing $rel again from its seed (numpy kernels: ${simd:+without }${simd:-default})"
        rm -rf "$stage/.regen"
        env -u NPY_DISABLE_CPU_FEATURES ${simd:+NPY_DISABLE_CPU_FEATURES="$simd"} "$python" -m data_synth --out "$stage/.regen/d" --quiet $args
        if (cd "$stage/.regen" && grep " $rel/" "$stage/carry-data.sha1" | sed "s| $rel/| d/|" | sha1sum --quiet -c -) >/dev/null 2>&1; then
          mv "$stage/.regen/d/dataset.parquet" "$stage/.regen/d/drivers.csv" "$stage/$rel/"; ok=1; break
        fi
      done
      rm -rf "$stage/.regen"
      if [ -z "$ok" ]; then
        # which libraries differ from those that wrote the packed drivers (packs since 2026-12-24)
        hint=$(grep -s "^$rel " "$stage/carry-data.versions" | cut -d' ' -f2- | "$python" -c '
import importlib.metadata as md, sys
want = sys.stdin.read().split()
print(" ".join(w for w in want if md.version(w.split("==")[0]) != w.split("==")[1]))' 2>/dev/null || true)
        echo "error: $rel: the drivers this machine writes from their seed are not the packed ones," \
          "and every resumed job would refit from nothing; nothing was unpacked." >&2
        if [ -n "$hint" ]; then
          echo "  they were written with $hint, which this Python lacks: $python -m pip install $hint," \
            "then unpack again" >&2
        else
          echo "  another CPU's numpy kernels write them otherwise: unpack on a machine like the one that" \
            "started the run, or start the run afresh" >&2
        fi
        exit 3
      fi
    done
    rm -f "$stage/carry-data.sha1" "$stage/carry-data.versions"
  fi
  [ -d "$run" ] && rmdir "$run"
  mv "$stage" "$run"; trap - EXIT
  echo "unpacked into $run"
  ;;
*) echo "usage: $0 pack RUN_DIR OUT_PREFIX | unpack OUT_PREFIX RUN_DIR" >&2; exit 2;;
esac
