# Paired comparison of two campaign arms run with the same campaign seed (trials paired by index):
#   python3 deploy/results/compare.py DIRS_A[@PLANNER] DIRS_B[@PLANNER] [LABEL_A LABEL_B]
# DIRS: comma-separated folders holding one arm's trials-*-of-*.json shard files; @PLANNER keeps
# that planner's trials only (to compare two planners on the same seeds). For every figure
# it prints both arms, the discordant pairs and the two-sided exact sign test on them (binomial,
# p = 0.5): the chance of a split at least that uneven if the arms did not differ.
import glob, json, math, statistics as st, sys

CONFIDENT_STD_M, WRONG_ERROR_M, WINDOW_S = 5.0, 10.0, 30.0


def load(spec):
    dirs, _, planner = spec.partition('@')
    records, cpu = {}, []
    for f in sorted(f for d in dirs.split(',') for f in glob.glob(f'{d}/trials-*-of-*.json')):
        shard = json.load(open(f))
        for r in shard['results']:
            if planner in ('', r['planner']):
                records[r['index'] if planner else (r['planner'], r['index'])] = r
        cpu += [t['cpu_s'] for t in shard['timing'] if planner in ('', t['planner'])]
    return records, cpu


def sign_test(only_a, only_b):
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def main():
    da, db = sys.argv[1], sys.argv[2]
    la, lb = (sys.argv[3], sys.argv[4]) if len(sys.argv) > 4 else ('A', 'B')
    (a, ca), (b, cb) = load(da), load(db)
    keys = sorted(set(a) & set(b))
    n = len(keys)
    print(f'{n} paired trials ({la}: {da}; {lb}: {db})')

    def pair(label, pred):
        fa = sum(pred(a[k]) for k in keys)
        fb = sum(pred(b[k]) for k in keys)
        oa = sum(pred(a[k]) and not pred(b[k]) for k in keys)
        ob = sum(pred(b[k]) and not pred(a[k]) for k in keys)
        print(f'{label}: {la} {fa}/{n}, {lb} {fb}/{n}; discordant: only {la} {oa}, only {lb} {ob}; sign test p = {sign_test(oa, ob):.3f}')

    def found_by(t):
        return lambda r: r['found'] and r['time_to_success_s'] is not None and r['time_to_success_s'] <= t

    for t in (300, 600, 900):
        pair(f'found by {t} s', found_by(t))
    tt = lambda r: r['time_to_success_s'] if r['found'] else 900.0
    d = [tt(b[k]) - tt(a[k]) for k in keys]
    earlier, later = sum(x < 0 for x in d), sum(x > 0 for x in d)
    print(f'median time to found (900 s if never): {la} {st.median(tt(a[k]) for k in keys):.0f} s, {lb} {st.median(tt(b[k]) for k in keys):.0f} s; '
          f'{lb} earlier in {earlier}, later in {later}; sign test p = {sign_test(earlier, later):.3f}')

    def holding_at_end(r):
        end = int(r['sim_time_s'] * 1e9) - 1
        return any(e is None or e >= end for s, e in r.get('holding_intervals_ns') or [])

    pair('holding at the end', holding_at_end)
    pair(f'confidently wrong for {WINDOW_S:.0f} s after 300 s', lambda r: r.get('longest_confidently_wrong_s', 0.0) >= WINDOW_S)
    pair('confidently wrong at the end', lambda r: r['final_std_m'] is not None and r['final_std_m'] < CONFIDENT_STD_M and r['final_error_m'] > WRONG_ERROR_M)
    print(f'median final error: {la} {st.median(a[k]["final_error_m"] for k in keys):.2f} m, {lb} {st.median(b[k]["final_error_m"] for k in keys):.2f} m')
    print(f'belief resets per trial (mean): {la} {st.mean(a[k].get("belief_resets", 0) for k in keys):.1f}, {lb} {st.mean(b[k].get("belief_resets", 0) for k in keys):.1f}')
    print(f'median trial CPU: {la} {st.median(ca):.1f} s, {lb} {st.median(cb):.1f} s')
    for label, r in ((la, a), (lb, b)):
        index = lambda k: k[1] if isinstance(k, tuple) else k
        misses = [k for k in keys if not r[k]['found']]
        never = [index(k) for k in misses if r[k]['final_std_m'] is None or r[k]['final_std_m'] > 10.0]
        print(f'misses of {label}: {[index(k) for k in misses]} (never converged, final σ > 10 m: {never})')


main()
