#!/usr/bin/env python3
"""Walking speed on the bus from `hobble record` files of hobble/r0/state: per file, the states,
the simulated seconds, episodes, falls, and the speed along +x over the longest episode.

    PYTHONPATH=target/tmp/python-mcap python3 results/walking-bus/speed.py FILE.mcap ...

(target/tmp/python-mcap: PyPI's mcap + mcap-protobuf-support, fetched by the services' test.)
"""
import sys
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
for path in sys.argv[1:]:
    states=[]
    with open(path,'rb') as f:
        for _,_,_,m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            states.append((m.sim_time_s, m.episode, m.position[0], m.fallen))
    states.sort()
    t0,ep0,x0,_=states[0]; t1,ep1,x1,_=states[-1]
    episodes=len(set(s[1] for s in states)); falls=sum(s[3] for s in states)
    # speed over the longest stretch of one episode
    by={}
    for t,e,x,f in states: by.setdefault(e,[]).append((t,x))
    e=max(by,key=lambda k: by[k][-1][0]-by[k][0][0]); seg=by[e]
    print(path, "states", len(states), "sim s %.1f"%(t1-t0), "episodes", episodes, "falls", falls, "speed in episode %d: %.3f m/s over %.1f s"%(e,(seg[-1][1]-seg[0][1])/(seg[-1][0]-seg[0][0]), seg[-1][0]-seg[0][0]))
