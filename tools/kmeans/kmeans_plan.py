"""`python tools/kmeans/kmeans_plan.py [--infos data/infos/train.pkl] [--out data/kmeans] [--k K]`:
the planning anchors: 6 per driving command (SparseDrive's kmeans_plan.py)."""
from _kmeans import main

if __name__ == "__main__":
    main("plan")
