# The paper's decoder: dim 256, 2 two-way layers, 8 heads, MLP 1024; K=4 <AFF> queries per view (the
# AffordanceHeadConfig defaults).
