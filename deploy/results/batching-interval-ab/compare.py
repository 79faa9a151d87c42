# Paired comparison of the batched-update A/B (run from the repository root): every-arrival vs 1 s batches, same trial seeds.
import json, glob, statistics as st
def load(arm):
    r={}
    for f in sorted(glob.glob(f'deploy/results/batching-interval-ab/interval-{arm}/trials-*-of-10.json')):
        for x in json.load(open(f))['results']: r[x['index']]=x
    return r
a,b=load(0),load(1)
idx=sorted(set(a)&set(b)); n=len(idx)
def found_by(x,t): return x['found'] and x['time_to_success_s'] is not None and x['time_to_success_s']<=t
for t in (300,600,900):
    fa=sum(found_by(a[i],t) for i in idx); fb=sum(found_by(b[i],t) for i in idx)
    only_a=sum(found_by(a[i],t) and not found_by(b[i],t) for i in idx); only_b=sum(found_by(b[i],t) and not found_by(a[i],t) for i in idx)
    print(f'found by {t}: every-arrival {fa}/{n}, batched {fb}/{n}; discordant pairs: only every-arrival {only_a}, only batched {only_b}')
tt=lambda x: x['time_to_success_s'] if x['found'] else 900.0
print('median time to found (900 if never): ', st.median(tt(a[i]) for i in idx), st.median(tt(b[i]) for i in idx))
print('median final error:', round(st.median(a[i]['final_error_m'] for i in idx),2), round(st.median(b[i]['final_error_m'] for i in idx),2))
d=[tt(b[i])-tt(a[i]) for i in idx]; print('median paired difference batched - every-arrival (s):', st.median(d))
def hold_end(x):
    iv=x.get('holding_intervals_ns') or []
    return any(e is None or e>=int(x['sim_time_s']*1e9)-1 for s,e in iv) if iv and isinstance(iv[0],list) else None
print('holding at end:', sum(bool(hold_end(a[i])) for i in idx), sum(bool(hold_end(b[i])) for i in idx))
ca=[];cb=[]
for f in glob.glob('deploy/results/batching-interval-ab/interval-0/trials-*.json'): ca+= [t['cpu_s'] for t in json.load(open(f))['timing']]
for f in glob.glob('deploy/results/batching-interval-ab/interval-1/trials-*.json'): cb+= [t['cpu_s'] for t in json.load(open(f))['timing']]
print('median trial CPU (s):', round(st.median(ca),1), round(st.median(cb),1))
