# K-nearest-neighbour critic (seed 003 §3.4): Q_i sees agent i and its K nearest
# agents by position, nearest first; its size does not grow with N.
kind: knn
k: 1                       # neighbours, 1 ≤ K < N
num_cells: [128, 128]
share_params: true         # shared weights keep the parameter count flat in N
