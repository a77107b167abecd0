"""What the window does, one controller per kind of work, between the panels (what the user
sets) and the engine (on workers, app.workers):

    jobs.py     the one worker life cycle on the GUI side (JobController) and the status
                bar's progress and Cancel (JobStatus)
    files.py    open, save, autosave, recent files, export, evaluation reports
    dataset.py  which subject and frame are shown; adding subjects; the shape scatter
    pose.py     the pose and shape shown: undoable edits (PoseEdit on the undo stack)
    fit_selected.py  fitting the selected subject (a JobController), its live curve and hand
    fit_all.py  fitting every subject on Dask (Fit all subjects)
    train_model.py   training a model over the dataset (a JobController)
    align.py    auto alignment (a JobController), the move/rotate handle, finger handles
    live.py     live sources and tracking
    background_compile.py  compiling the fit's kernels ahead on a fresh install

Controllers are QObjects of the GUI thread; they reach the window's panels through the
panels' methods and signals, and draw through app.scene.Scene.
"""
