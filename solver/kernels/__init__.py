"""Compiled (numba) kernels of a Gauss-Newton step's per-point work, and of other per-point loops.

- blend: the deformation of points, their arms and their normals by the blended node transforms;
- pairs: the per-point metrics Q, Q (f - c) and r·r of the point-pair data terms;
- blocks: Bᵀ Q B as 6x6 (or 12x12) blocks per node pair scattered into its sparse pattern, Bᵀ Q r, and the
  products with Bᵀ Q B kept factored;
- sampling: farthest-point sampling (the graph's nodes, the global matching's samples);
- planes: the k-NN plane fits of point-cloud normals (covariance, eigenvectors, the angular gap of boundaries),
  and normals' dot products along graph edges;
- windows: Gaussian-window moments of the luminance around points (the color guides' descriptors);
- descriptors: the local shape descriptors' histogram blocks (the orientation search's cues);
- paths: shortest-path distances from a few sources (the global matching's geodesics).

Every kernel is serial (`parallel=False`), releases the GIL (`nogil=True`) and is cached on disk (`cache=True`,
so a second process loads it instead of compiling). Threads come from the callers, within the thread budget
(solver.threads): the tracking step already splits its data term by points over two threads
(solver.sequence.tracking.TwoThreadTerms). Inputs are float64 / int64; the wrappers convert.
"""
