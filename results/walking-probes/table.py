import json, sys
rows = {}
for name in sys.argv[1:]:
    d = json.load(open(f"{name}/summary.json"))
    for e in d["episodes"]:
        rows.setdefault(e["damage"], {})[name] = e
names = sys.argv[1:]
print("| damage | " + " | ".join(n.split('/')[-1] for n in names) + " |")
print("|---|" + "---|" * len(names))
for dmg, by in rows.items():
    cells = []
    for n in names:
        e = by.get(n)
        cells.append("" if e is None else f"{e['falls']} falls, {e['distance_before_first_fall_m']:.1f} m, {e['mean_speed_m_s']:.2f} m/s, {e['heading_drift_deg']:.0f}°")
    print(f"| {dmg} | " + " | ".join(cells) + " |")
