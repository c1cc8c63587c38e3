import csv,sys,glob,os
for d in sorted(glob.glob(sys.argv[1]+'/eval_*')):
    f=os.path.join(d,'trials.csv')
    if not os.path.exists(f): continue
    R=list(csv.DictReader(open(f)))
    mis=[r for r in R if r['mismatched_start']=='True']
    nom=[r for r in R if r['mismatched_start']!='True']
    s=lambda L,k: sum(r[k]=='True' for r in L)
    print(os.path.basename(d), 'n',len(R),'| mis',len(mis),'succ',s(mis,'success'),'h*',s(mis,'reached_h_star'),'| nom',len(nom),'succ',s(nom,'success'))
