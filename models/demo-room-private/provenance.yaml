what: the default retrain recipe on the demo's 8 s room; its watermark is published,
  so it is no secret
scene: evtool simulate demo-out/scene-room --preset room --seed 7 --duration 8 (what
  make demo writes)
scene_events_md5: 7172a5e1eb5b16d5c55bc481f75d7e51
retrain: evtool retrain --scene demo-out/scene-room --out runs/demo-private --seed
  1
retrain_wall_s: 6801.2
steps: 2000
