"""What results are written as.

    export.py          result.glb / result.json writers (pairs and sequences)
    gltf_animation.py  the animated GLB of a sequence: a morph target per frame; its reader
    preview.py         preview.png: a numpy rasterizer coloured by residual, and a PNG writer
"""
