# Paired comparison of two campaign arms with the same trial seeds (run from the repository root):
#   python3 deploy/results/walk-per-interval-ab/compare.py DIRS_A DIRS_B [LABEL_A LABEL_B]
# DIRS: comma-separated folders holding the trials-*-of-*.json shards of one arm; trials are
# paired by index. This folder's A/B, 1 s batches with the walk per 0.15 s against every arrival
# (paired.txt):
#   python3 deploy/results/walk-per-interval-ab/compare.py \
#     deploy/results/batching-interval-ab/interval-0,deploy/results/walk-per-interval-ab/every-arrival \
#     deploy/results/walk-per-interval-ab/batched-walk every-arrival batched+walk
import json, glob, sys, statistics as st

def load(dirs):
    r, cpu = {}, []
    for f in sorted(f for d in dirs.split(',') for f in glob.glob(f'{d}/trials-*-of-*.json')):
        j = json.load(open(f))
        for x in j['results']:
            r[x['index']] = x
        cpu += [t['cpu_s'] for t in j['timing']]
    return r, cpu

da, db = sys.argv[1], sys.argv[2]
la, lb = (sys.argv[3], sys.argv[4]) if len(sys.argv) > 4 else ('A', 'B')
(a, ca), (b, cb) = load(da), load(db)
idx = sorted(set(a) & set(b)); n = len(idx)
def found_by(x, t): return x['found'] and x['time_to_success_s'] is not None and x['time_to_success_s'] <= t
for t in (300, 600, 900):
    fa = sum(found_by(a[i], t) for i in idx); fb = sum(found_by(b[i], t) for i in idx)
    oa = sum(found_by(a[i], t) and not found_by(b[i], t) for i in idx)
    ob = sum(found_by(b[i], t) and not found_by(a[i], t) for i in idx)
    print(f'found by {t} s: {la} {fa}/{n}, {lb} {fb}/{n}; discordant pairs: only {la} {oa}, only {lb} {ob}')
tt = lambda x: x['time_to_success_s'] if x['found'] else 900.0
print(f'median time to found (900 if never): {la} {st.median(tt(a[i]) for i in idx):.0f} s, {lb} {st.median(tt(b[i]) for i in idx):.0f} s')
d = [tt(b[i]) - tt(a[i]) for i in idx]
print(f'median paired difference {lb} - {la}: {st.median(d):.0f} s; {lb} earlier in {sum(x < 0 for x in d)}, later in {sum(x > 0 for x in d)}')
print(f'median final error: {la} {st.median(a[i]["final_error_m"] for i in idx):.2f} m, {lb} {st.median(b[i]["final_error_m"] for i in idx):.2f} m')
def hold_end(x):
    iv = x.get('holding_intervals_ns') or []
    return any(e is None or e >= int(x['sim_time_s'] * 1e9) - 1 for s, e in iv)
print(f'holding at the end: {la} {sum(hold_end(a[i]) for i in idx)}/{n}, {lb} {sum(hold_end(b[i]) for i in idx)}/{n}')
print(f'median trial CPU: {la} {st.median(ca):.1f} s, {lb} {st.median(cb):.1f} s (as measured on the machine of each arm)')
# A miss whose final σ is still near the prior's (~20 m) never localized anything: the team did not
# meet the plume (the planner's corner trap, BENCHMARKS.md "Known limitations": the robots patrol
# the area's edges, chasing hypotheses whose plumes leave the area). The others localized but did
# not hold the criterion for the window.
def misses(r):
    m = [i for i in idx if not r[i]['found']]
    return [i for i in m if r[i]['final_std_m'] > 10.0], [i for i in m if r[i]['final_std_m'] <= 10.0]
for label, r in ((la, a), (lb, b)):
    never, lapsed = misses(r)
    print(f'misses of {label}: never converged (final σ > 10 m) {never}, converged but not held {lapsed}')
