#!/usr/bin/env python3
"""Seed 0 of results/walking-height-20 (the shipped model) beside seed 0 of each fine-tune's evaluation.

    python3 results/walking-finetunes/compare_seed0.py > results/walking-finetunes/compare-seed0.md
"""
import csv
import os

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def episodes(path):
    rows = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            if r["controller"] == "mpc" and r["seed"] == "0":
                rows[r["damage"]] = r
    return rows


def cell(r):
    if r is None:
        return "-"
    return "%s falls, %.1f m, %.2f m/s" % (
        r["falls"], float(r["distance_before_first_fall_m"]), float(r["mean_speed_m_s"]))


shipped = episodes(os.path.join(ROOT, "results", "walking-height-20", "episodes.csv"))
mirror = episodes(os.path.join(HERE, "mirror", "episodes.csv"))
print("Seed 0, 60 s per episode: falls, distance before the first fall, mean speed.\n")
print("| damage | shipped (results/walking-height-20) | mirror fine-tune |")
print("|---|---|---|")
for damage, r in shipped.items():
    print("| %s | %s | %s |" % (damage, cell(r), cell(mirror.get(damage))))
