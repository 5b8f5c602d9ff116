what: the default retrain recipe on the demo's 8 s room; its watermark is published,
  so it is no secret
scene: evtool simulate demo-out/scene-room --preset room --seed 7 --duration 8 (what
  make demo writes)
scene_events_md5: 7172a5e1eb5b16d5c55bc481f75d7e51
retrain: evtool retrain --scene demo-out/scene-room --out runs/demo-private --seed
  1
retrain_wall_s: 6801.2
steps: 2000
# the room's events on an 8 (time) x 4 x 4 grid (toolkit/demo.py events_grid), computed
# 2026-12-24 from the events whose md5 is above: the demo's same-room check when a
# simulator change moves a few events by rounding (the md5 then differs)
scene_events_grid: [
  118331, 91985, 102027, 122587, 96087, 88150, 71756, 75502, 112489, 80906, 64233, 91877,
  106859, 76004, 81856, 102749, 96761, 146180, 108572, 95037, 71930, 91923, 98047, 72931, 73564,
  103068, 94212, 64250, 46617, 58644, 63222, 47692, 36950, 42399, 77192, 54309, 32399, 30176,
  41129, 40939, 20905, 44913, 55732, 60448, 36177, 32370, 56538, 41780, 91491, 115623, 83913,
  85175, 160399, 129583, 114824, 80433, 90276, 116840, 104473, 81463, 117073, 116522, 88006,
  52976, 56523, 58671, 58592, 88942, 81367, 72142, 96277, 94766, 67675, 63648, 74167, 80019,
  90295, 57085, 76364, 107360, 36157, 45271, 39066, 33223, 19338, 47906, 38968, 39027, 32809,
  42990, 46189, 41050, 21678, 52128, 88224, 79172, 31113, 21546, 20552, 19773, 14639, 17835,
  17044, 13447, 21055, 34394, 47114, 25380, 12549, 37310, 33728, 38920, 37554, 44387, 60647,
  60700, 39948, 50020, 59646, 45786, 29845, 44984, 76209, 81354, 41781, 25898, 21093, 44087]
