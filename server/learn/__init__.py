"""Grasp synthesis: the paper's CVAE, trained on the studio's exports, judged in MuJoCo (docs/learn.md).

Modules (import them directly; importing this package imports neither torch nor MuJoCo)::

    server.learn.fk        TorchFK (mj_kinematics in torch), HandFK (palm pose + theta_RH -> bodies)    [torch]
    server.learn.clouds    object_cloud (mesh, object frame), hand_cloud (MJCF at rest, per body)
    server.learn.data      read_export: an NPZ/Parquet export + manifest -> GraspTable
    server.learn.scripted  scripted_records: a small real training set from the scripted grasps
    server.learn.model     CVAE: DGCNN encoders, cross-attention, posterior (latent 4), per-hand heads  [torch]
    server.learn.presets   PRESETS: tiny, cpu, paper (data)
    server.learn.train     train, load_model, list_models: checkpoints, resume, stored models           [torch]
    server.learn.sample    sample_grasps, validate (execute + judge in MuJoCo)                          [torch]
    server.learn.evaluate  evaluate, write_report: lift success vs nearest-neighbour retrieval          [torch]
    server.cli.learn       ufg learn seed | train | list | show | sample | eval
"""

__all__: list[str] = []
