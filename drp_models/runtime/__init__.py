"""What runs need around the method: run folders, checkpoints, safe writes, devices, DDP.

- :mod:`~drp_models.runtime.run_folder`: config.json, metrics.jsonl, TensorBoard
  (:class:`~drp_models.runtime.run_folder.RunLogger`);
- :mod:`~drp_models.runtime.checkpoint`: checkpoints, verified loads, RNG states;
- :mod:`~drp_models.runtime.atomic_write`: the one helper every file is written through;
- :mod:`~drp_models.runtime.run_lock`: one live process per run folder;
- :mod:`~drp_models.runtime.stop_signals`: SIGINT / SIGTERM end a run after a checkpoint;
- :mod:`~drp_models.runtime.device`: CUDA or CPU, bf16 autocast, the ``--device`` check;
- :mod:`~drp_models.runtime.allocator`: freed memory kept for reuse on CPU (glibc);
- :mod:`~drp_models.runtime.inplace`: ELU activations computed in place;
- :mod:`~drp_models.runtime.command_errors`: what a ``drp`` command reports on one line.

Used by pre-training (:mod:`drp_models.pretrain`) and fine-tuning (:mod:`agents`).
"""
