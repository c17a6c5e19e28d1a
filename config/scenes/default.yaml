# The built-in default scene: the upper abdomen of a supine adult from the synthetic CT phantom
# (soft_tissue_sim/building/phantom.py, generated in code: no outside data), taken through the whole chain
# of the patent: classical segmentation (HU window + seed) -> surfaces -> tets -> model.
# Soft organs: liver, gallbladder (attached to the liver's underside), right kidney; hard tissue:
# the skeleton (spine and ribs 9-12, joined in the phantom, so one segment). World frame RAS in
# metres (+x patient right, +y anterior, +z superior), right-handed as NIfTI and 3D Slicer.
# Each window and seed was checked to give that organ alone (Dice against the phantom's
# labels, 0.95-0.97: test/test_phantom.py).
name: default_abdomen
frame_id: scene
# Supine, gravity points posterior (-y). In the body the organs' weight is carried by the tissues
# around them, which the scene does not model, and the CT shows the organs already under that
# load; a mass-spring liver of 5 kPa hanging from its ligaments alone would sag by centimetres.
# So the default scene compensates gravity (zero); set [0.0, -9.8, 0.0] to feel the weight.
gravity: [0.0, 0.0, 0.0]

volumes:
  abdomen: {phantom: abdominal_ct}      # int16 HU, 1.5 mm voxels, seed 0

hard_tissue:
  - name: skeleton
    source:
      volume: abdomen
      segment: {window_hu: [300, 3000], seed: [0.0, -0.055, 0.0]}   # vertebral body at L1
    resolution: 0.01

organs:
  - name: liver
    source:
      volume: abdomen
      # Portal-venous liver is about 105 HU; the window stays above the muscle wall (50 HU) and
      # the bile (12 HU) and below the kidney (165 HU), which fat keeps apart anyway.
      segment: {window_hu: [65, 150], seed: [0.07, 0.0, 0.07]}
    material: {E: 5000.0, rho: 1060.0, zeta: 0.2, beta: 0.05}   # parenchyma, 3-10 kPa
    resolution: 0.008
    color: [0.55, 0.2, 0.15]
    anchors:
      # The coronary and triangular ligaments and the bare area hold the liver's top to the
      # diaphragm: particles within 12 mm of the plane of its dome (top at about z = 0.137 m).
      - {plane: {point: [0.0, 0.0, 0.137], normal: [0.0, 0.0, 1.0]}, distance: 0.012}
      # The bare area on its posterior face is fused to the diaphragm and the posterior wall,
      # which carry the liver's weight in the supine patient (gravity is posterior).
      - {box: {min: [-0.1, -0.1, 0.03], max: [0.2, -0.05, 0.2]}}
  - name: gallbladder
    source:
      volume: abdomen
      # Bile is about 12 HU, between fat (-90) and liver (105): the window also holds the thin
      # rim where the liver's surface blurs into the fat, and the gallbladder touches that rim;
      # the opening cuts it (without it the segment leaks round the whole liver).
      segment: {window_hu: [-30, 45], seed: [0.045, 0.018, -0.002], opening_radius: 0.002}
    material: {E: 20000.0, rho: 1030.0, zeta: 0.2, beta: 0.05}  # wall, 10-50 kPa
    resolution: 0.005
    color: [0.35, 0.55, 0.2]
  - name: kidney
    source:
      volume: abdomen
      # Enhancing cortex about 165 HU, in perirenal fat (-90 HU).
      segment: {window_hu: [80, 400], seed: [0.088, -0.048, -0.035]}
    material: {E: 10000.0, rho: 1050.0, zeta: 0.2, beta: 0.05}  # 5-20 kPa
    resolution: 0.007
    color: [0.6, 0.25, 0.3]
    anchors:
      # Retroperitoneal: its posterior face lies on the posterior abdominal wall (y < -0.065 m).
      - {box: {min: [0.04, -0.1, -0.11], max: [0.14, -0.065, 0.03]}}

interfaces:
  # The gallbladder is fused to the liver in its fossa (the patent's membrane).
  - {organs: [gallbladder, liver], capture_distance: 0.004, stiffness: 300.0, attached: true}
