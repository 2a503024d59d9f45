# The study's bench (Section II-C) as a simulated rig: a Vantage 128 with a P4-2v looking down into
# a water bath in a glass beaker, a da Vinci curved scissor tool on a UR5e, its tip 5 mm beyond a
# 3-D printed holder that carries seven fibres, the tip about 40 mm deep. The `sim` section is the
# world's truth (the orchestrator never reads it). Each value says what it stands for and where it
# comes from: [S] sourced (the source named), [E] an estimate (the argument given).
# Calibrate before running a sweep on it:  hil calibrate --rig protocols/sim_rig_bench.yaml
name: sim-bench
kind: sim
nominal_probe_pose_in_base: {translation_mm: [450.0, 0.0, 100.0], rotation_deg: [180.0, 0.0, 0.0]}
workspace_box_mm: {min_mm: [350.0, -60.0, 30.0], max_mm: [550.0, 60.0, 95.0]}
tool_rotation_deg: [180.0, 0.0, 0.0]     # the tool points straight down, along the probe's axial axis
tip_lit_length_mm: 3.0                   # what the lab knows of its tool: the scissor's lit metal (sim.tool.tip below)
robot_limits: {max_speed_mm_s: 250, max_accel_mm_s2: 1500}
laser_limits: {wavelength_nm: [690, 950], prf_hz: [1, 20]}
sim:
  seed: 0
  # Medium: water at 20 °C. [S] c = 1404.3 + 4.7 T - 0.04 T^2 m/s (Marczak, JASA 1997; Lubbers &
  # Graaff 1998): 1482 m/s at 20 °C, about +3 m/s per °C.
  sound_speed_m_s: 1482
  # What the Vantage sequence assumes and writes in every frame header: its default 1540 m/s
  # (soft tissue's conventional value) [S: Verasonics' default Resource.Parameters.speedOfSound].
  assumed_sound_speed_m_s: 1540
  # The probe's lens between the elements and the water: silicone rubber, slower than water [E: RTV
  # silicone lenses run about 1000 m/s; 1 mm is a typical phased-array lens thickness; its ~0.3 us of
  # extra flight is a fixed delay the raw channel data carry and calibration absorbs].
  layers:
    - {thickness_mm: 1.0, sound_speed_m_s: 1000}
  # A water bath has no random phase screen [S: design notes on Hinkelman, Szabo & Waag, JASA 1997:
  # chest wall 21 ns rms]; what remains is thermal inhomogeneity of an unstirred bath [E: 0.1-0.2 °C
  # across the path is 0.3-0.6 m/s, about 5-10 ns at 40 mm], broad (10 mm) and drifting over minutes.
  aberration: {rms_ns: 5.0, correlation_mm: 10.0, drift_period_s: 600}
  # No noise scaled to the signal: the floor below is the noise of this bench.
  channel_snr_db: null
  # The scissor tip: the lit, exposed metal from the geometric tip 3 mm up the tool axis, about 1 mm
  # across [E: a 5 ns pulse heats only the metal's surface; the seven fibres' spot converges on the
  # tip (Eddins & Bell, JBO 2017 [S]); the source's centroid lies 1-2 mm from the tip, 1.5 mm here].
  tip_diameter_mm: 1.0
  tip_amplitude: [0.9, 1.1]      # per pulse, each of the tip's spheres [E: a static fibre imbalance of ~10 %]
  tool:
    tip: {length_mm: 3.0, spheres: 4}
    # The 3-D printed holder 5 mm proximal along the tool axis [S: the seed, Section II-C: the tip
    # sticks out 5 mm beyond the holder], lit by the fibres' own light: a weak source -25 to -10 dB
    # below the tip [E: the seed's Fig. 3 "low-amplitude proximal artifact"; Allard et al., JMI 2018,
    # report > 10 dB contrast for such a holder [S]]; a 2 mm face [E].
    holder: {offset_mm: 5.0, amplitude: [0.056, 0.32], diameter_mm: 2.0}
  # The beaker's side wall, a plane 30 mm lateral of the probe's axis (the probe sits off the
  # centre of a ~90 mm beaker): glass against water reflects 0.79 of the pressure at normal
  # incidence [E from impedances: borosilicate ~12.5 MRayl, water 1.48 MRayl, (12.5-1.48)/(12.5+1.48)].
  # The bottom's image lies beyond the 1024-sample record (128 mm at 1482 m/s) and is left out;
  # the water surface lies behind the probe face, where the array does not listen.
  reflectors:
    - {point_mm: [30.0, 0.0, 40.0], normal: [1.0, 0.0, 0.0], coefficient: 0.79}
  # The random reflections of Table I stay beside the wall's geometric one.
  reflection_artifacts: {count: [0, 1], amplitude: [0.01, 0.5], bright_fraction: 0.05, bright_amplitude: [0.77, 1.05]}
  clutter: {count: [0, 0], amplitude: [0.05, 0.3], depth_above_tip_mm: [2, 15]}
  # The front end's floor: band-passed noise independent of the signal, 12 counts rms where the
  # tip at 40 mm peaks at about 2000 [E: a few to ~20 counts rms depending on gain; a 14-bit front
  # end of this class has 0.63-0.9 nV/sqrt(Hz) input noise (TI AFE5812/5818 datasheets [S], not
  # confirmed to be the Vantage's chip)], shaped by the P4-2v's band, 1.7-3.7 MHz [E: 2.7 MHz, 74 %].
  noise_floor_counts: 12
  noise_band_mhz: [1.7, 3.7]
  # The Q-switch's pickup: a common-mode burst on all 64 channels at t = 0, ringing down in ~1 us
  # [E: 0.2-2 us, possibly to saturation; the tip at 40 mm arrives at ~27 us].
  pickup: {amplitude_counts: 3000, ring_us: 1.0, frequency_mhz: 2.7}
  # Element sensitivity spread 1 dB sd and one dead element [E: +-1-2 dB, 0-2 dead of 64; gain
  # matching of such front ends +-0.5 dB typical (TI datasheets) [S]; element faults are unusual
  # (Mårtensson et al., Eur J Echocardiogr 2009, 676 probes) [S]].
  elements: {gain_sd_db: 1.0, dead: [17]}
  # Pulse-to-pulse energy spread of the OPO's output [E: 3-8 % rms; no Phocus datasheet figure];
  # the signal scales with each pulse's energy, which /laser/pulse's energy_mj carries.
  laser_energy_sd: 0.05
  # The arm: UR5e repeatability +-0.03 mm [S: UR5e datasheet, ISO 9283]; path-following error
  # 0.05 mm rms at 10 mm/s [E: unspecified, expected < 0.1 mm]; the reported pose 3 ms behind the
  # real motion [E: 2-4 ms for actual_TCP_pose at 500 Hz]; the tool's real tip 1.2 mm along the
  # tool and 0.8 / 0.5 mm across it from the configured TCP [E: a hand-measured TCP is off by 0.5-2 mm],
  # which calibration must absorb.
  robot_errors: {repeatability_mm: 0.03, path_error_mm: 0.05, pose_lag_ms: 3.0, tcp_offset_error_mm: [0.8, -0.5, 1.2]}
  probe_pose_in_base: {translation_mm: [450.6, -0.4, 100.3], rotation_deg: [180.4, -0.6, 0.8]}
  scanner_lag_ms: 0
  robot_start_mm: [431.0, 0.0, 75.0]     # above the sweep start: the approach is a pure descent
  faults: []
