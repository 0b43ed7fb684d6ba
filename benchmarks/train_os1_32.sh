#!/bin/bash
# Train, export and benchmark the 32-row RecNet (`mini` variant, the paper's LTU OS1-32 model,
# 32x450 -> 128x32) on simulated OS1-32 drives. Resumable: re-running a stage with
# `--resume $RUNS/<stage>.pt` in place of `--init` continues it. See docs/MODEL_CARD.md.
#   RUNS=/path/to/runs benchmarks/train_os1_32.sh [sim|train|train2|train3|train4|train5|train6|train7|train8|train9|proxy|export|bench]...
set -euo pipefail
RUNS=${RUNS:-runs/os1-32}
THREADS=${THREADS:-1}
RC=${RECCODEC:-reccodec}
PY=${PYTHON:-python}
TRAIN="$RC train --data $RUNS/sim --sensor os1-32 --variant mini --batch 16 --threads $THREADS --holdout 53:0-99 --val-every 500"
# simulated drives plus the 46 KITTI 00 training frames re-projected to 32x450 (runs 2 to 9)
MIX="$RC train --data $RUNS/sim --data ${KITTI:-../shared/data/kitti} --sensor os1-32 --batch 16 --threads $THREADS --holdout 00:80-100,198,199;53:0-99"
mkdir -p "$RUNS"
stages=("$@")
[ ${#stages[@]} -gt 0 ] || stages=(sim train export bench)
for stage in "${stages[@]}"; do
  case $stage in
    sim)  # training drives 51, 52, 54, 55; validation 53; prior 56, 57 (+ 58 calibration); evaluation 977
      for s in 51 52 54 55; do $RC sim --out "$RUNS/sim" --scans 400 --seed $s --sequence $s --sensor os1-32 -q -f; done
      $RC sim --out "$RUNS/sim" --scans 100 --seed 53 --sequence 53 --sensor os1-32 -q -f
      for s in 56 57 58; do $RC sim --out "$RUNS/priorsim" --scans 200 --seed $s --sequence $s --sensor os1-32 -q -f; done
      $RC sim --out "$RUNS/evalsim" --scans 200 --seed 977 --sequence 77 --sensor os1-32 -q -f
      mkdir -p "$RUNS/evalsub"
      for i in $(seq 0 4 199); do ln -sf "$(realpath "$RUNS")/evalsim/sequences/77/velodyne/$(printf %06d $i).bin" "$RUNS/evalsub/"; done ;;
    train)  # one-cycle stages: 250 steps at 1e-3, 2000 at 1e-3, 1500 at 5e-4 (the model card's first stage was a
            # 4000-step schedule stopped at its step-250 checkpoint; --steps 250 runs a whole short cycle instead)
      $TRAIN --out "$RUNS/mini1.pt" --steps 250 --lr 1e-3 --seed 0
      $TRAIN --out "$RUNS/mini2.pt" --init "$RUNS/mini1.pt" --steps 2000 --lr 1e-3 --seed 1
      $TRAIN --out "$RUNS/mini3.pt" --init "$RUNS/mini2.pt" --steps 1500 --lr 5e-4 --seed 2 ;;
    train2)  # the second run: simulated drives plus the 46 KITTI 00 training frames re-projected to 32x450
      $MIX --variant mini --val-every 1000 --steps 8000 --lr 1e-3 --seed 0 --out "$RUNS/mix.pt" ;;
    train3)  # the third run: the mini-wide variant (twice the mini's features, the same 128x32 latent), same data
      $MIX --variant mini-wide --val-every 1000 --steps 4000 --lr 1e-3 --seed 0 --out "$RUNS/wide.pt" ;;
    train4)  # the fourth run: the mini-fine variant (a 128x64 latent, 5.6 degrees of azimuth a column), same data
      $MIX --variant mini-fine --val-every 1000 --steps 4000 --lr 1e-3 --seed 0 --out "$RUNS/fine.pt" ;;
    train5)  # the fifth run: mini-fine with an absolute-error range term (--range-loss l1), same data
      $MIX --variant mini-fine --range-loss l1 --val-every 1000 --steps 4000 --lr 1e-3 --seed 0 --out "$RUNS/fine-l1.pt" ;;
    train6)  # the third run's weights fine-tuned with the metric range term (--range-loss metric)
      $MIX --variant mini-wide --range-loss metric --val-every 500 --steps 1500 --lr 5e-4 --seed 1 \
          --init "$RUNS/wide.pt" --out "$RUNS/wide-metric.pt" ;;
    train7)  # the fourth run's weights fine-tuned with the metric range term
      $MIX --variant mini-fine --range-loss metric --val-every 500 --steps 1500 --lr 5e-4 --seed 1 \
          --init "$RUNS/fine.pt" --out "$RUNS/fine-metric.pt" ;;
    train8)  # the sixth run continued: 1,500 more metric steps
      $MIX --variant mini-wide --range-loss metric --val-every 500 --steps 1500 --lr 3e-4 --seed 2 \
          --init "$RUNS/wide-metric.pt" --out "$RUNS/wide-metric2.pt" ;;
    train9)  # the eighth run continued: 3,000 more metric steps
      $MIX --variant mini-wide --range-loss metric --val-every 1000 --steps 3000 --lr 3e-4 --seed 3 \
          --init "$RUNS/wide-metric2.pt" --out "$RUNS/wide-metric3.pt" ;;
    proxy)  # the real proxy: the 14 held-out KITTI frames thinned to the OS1-32's beams
      V="${KITTI:-../shared/data/kitti}/sequences/00/velodyne"
      $PY benchmarks/os1_32_proxy.py --out "$RUNS/proxy" "$V"/0000{8,9}[02468].bin "$V"/{000095,000100,000198,000199}.bin ;;
    export)  # float16 weights + latent prior into reccodec/weights/ (only ship a model that works)
      $PY -c "from reccodec.learn.train import export_weights; print(export_weights('${CKPT:-$RUNS/mini3.pt}', 'recnet-os1-32-v1'))"
      $PY -m reccodec.learn.prior_fit --model recnet-os1-32-v1 --id prior-recnet-os1-32-v1-a \
          --fit "$RUNS/priorsim:56" --fit "$RUNS/priorsim:57" --calib "$RUNS/priorsim:58" ;;
    bench)  # held-out seed 977, every 4th of 200 scans, against the original cloud
      $RC bench "$RUNS/evalsub" --out "$RUNS/bench" --sensor os1-32 --no-ssim --repeats 1 \
          --codecs recnet-f16,recnet-int8,recnet-r1,recnet-r3,recnet-r5,range-e0.2,range-e0.05 ;;
    *) echo "unknown stage $stage (sim, train, train2, train3, train4, train5, train6, train7, train8, train9, proxy, export, bench)" >&2; exit 2 ;;
  esac
done
