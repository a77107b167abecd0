"""HandStudio's engine: the numerics of Khamis et al., CVPR 2015, in parts that follow the
paper and the data flow. Each part imports only the parts listed below it (import-linter
contracts in pyproject.toml); none imports Qt, VTK or pyvista.

    evaluate/  section 5: the evaluation protocol (Dask) and its figures; joint error
               against the public datasets' annotations
    files/     projects (.hsproj) and exporters (glTF, OBJ/PLY, JSON/CSV)
    learn/     Algorithm 1 and eq. (9)-(16): the trainer, its joint LM, ARAP, the PCA baseline
    fit/       sections 3-4, eq. (11), (17)-(24): energy, robust kernels, the LM, schedules,
               initialisation, IK, tracking, fit results
    data/      cameras, depth images, point-cloud and dataset files (and the public hand
               datasets), recordings (and RealSense .bag/.db3), live sources (Kinect v2,
               RealSense), synthetic data
    surface/   eq. (8): the Loop subdivision limit surface
    model/     section 2, eq. (1)-(7): the hand model, kinematics, joint limits, template
    core/      errors, atomic files, npz files, cancellation and progress

Which module and function implement each equation: the first table of docs/method.md.
"""
