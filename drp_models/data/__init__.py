"""The video data pipeline of pre-training: readers, corpora, extraction, shards, the sampler.

- :mod:`~drp_models.data.video_io`: video files and frame folders as uint8 RGB arrays, and back;
- :mod:`~drp_models.data.corpora`: the three corpus layouts (files, SSV2, frame folders);
- :mod:`~drp_models.data.sim_videos`: ``drp videos``, the simulator corpus as a corpus folder;
- :mod:`~drp_models.data.split`: the held-out split (``split.json``) of a corpus and its cache;
- :mod:`~drp_models.data.contact_sheet`: a few frames of every source of a cache, tokens drawn;
- :mod:`~drp_models.data.extract`: ``drp extract``, the atomic-action cache built in shards;
- :mod:`~drp_models.data.shards`: the shard format, written and read in one place;
- :mod:`~drp_models.data.sampler`: :class:`~drp_models.data.sampler.ClipSampler`, random
  windows of a cache as torch batches.
"""
