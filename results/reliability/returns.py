import json,sys
r=json.load(open(sys.argv[1]))
print(r['kills'], round(r['seconds']), 'violations', r['violations'], 'slow', r['slow_recoveries'])
rows=r['returns']
nan=float('nan')
g=lambda b,k: b[k] if b[k] is not None else float('inf')
tilted=[b for b in rows if g(b,'tilt_at_return_deg')>=45]
upright=[b for b in rows if g(b,'tilt_at_return_deg')<45]
for name,s in (('tilted>=45',tilted),('upright',upright)):
    w=sorted(g(b,'walk_again_s') for b in s)
    print(name, len(s), 'walk again s:', [round(x,2) for x in w], 'falls', sum(b['falls'] for b in s))
