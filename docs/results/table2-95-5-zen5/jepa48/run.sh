#!/bin/bash
# JEPA 95/5 with 4x the cpu profile's pretraining epochs (48 instead of 12), then the grid's fine-tuning
s=$1
cd /work/main
T=.venv/bin/tactedge
$T pretrain --method jepa --data out/synth.tds --split 95/5 --seed $s --profile cpu --epochs 48 \
  --threads 1 --resume --out out/jepa48/enc-s$s > out/jepa48/pretrain-s$s.log 2>&1 || exit 1
$T train --data out/synth.tds --out out/jepa48/run-s$s --split 95/5 --profile cpu --epochs 50 --patience none \
  --seed $s --threads 1 --init out/jepa48/enc-s$s --force --json > out/jepa48/train-s$s.json 2> out/jepa48/train-s$s.log
echo "done $s rc=$?" >> out/jepa48/done.txt
