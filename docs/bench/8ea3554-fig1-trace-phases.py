import json,gzip,sys
from collections import defaultdict
t=json.load(gzip.open(sys.argv[1]))
ev=[e for e in t['traceEvents'] if e.get('ph')=='X' and e.get('cat') in ('kernel','gpu_memcpy','gpu_memset')]
ev.sort(key=lambda e:e['ts'])
names=[e['name'] for e in ev]
def first(sub,start):
    for i in range(start,len(ev)):
        if sub in names[i]: return i
    return None
marks=[('DFSPH: alpha, divergence, non-pressure, density','compute_density_alpha'),('advect','_begin_speed_max'),('CCD pass 1','ccd_liquid_cloth'),
('attach: grid, walks, node coupling','_count_cells'),('PD (20 iterations)','predict_'),('strain limiting','limit_strain'),('collisions','collide_colliders'),
('finish, share + CCD pass 2 mesh + pores','_finish_step'),('CCD pass 2','ccd_liquid_cloth'),('porous grid, flow, absorb, emit','_count_cells'),
('compaction','_mark_keep'),('control + pores + grids + lists','_interpolate_pins'),('END','compute_density_alpha')]
acc=defaultdict(list)
i=first('compute_density_alpha',0)
while True:
    ts=[];j=i;ok=True
    for name,sub in marks:
        j=first(sub,j)
        if j is None: ok=False;break
        ts.append(ev[j]['ts']);j+=1
    if not ok: break
    for k in range(len(marks)-1): acc[marks[k][0]].append(ts[k+1]-ts[k])
    acc['TOTAL'].append(ts[-1]-ts[0])
    i=j-1
n=len(acc['TOTAL']); print('substeps',n)
for k,v in acc.items(): print(f"{k:45s} {sum(v)/n:7.1f} us  (min {min(v):6.1f}, max {max(v):7.1f})")
