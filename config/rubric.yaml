# Default grading rubric of `haptic-anatomy grade` (haptic_anatomy/grading/rubric.py), for the
# organs of the default scene (config/scenes/default.yaml): liver, gallbladder, kidney.
#
# Schema (every field optional; SI units, named in the keys; an unknown field is an error):
#   name                  text, shown in the reports (default: the file's name)
#   contact_debounce_s    s >= 0: contacts less than this apart count as one (default 0.05)
#   max_duration_s        s > 0: item "duration", the session lasts at most this
#   max_peak_force_n      N > 0: item "peak_force", the peak force on the hand is at most this
#   min_smoothness_sparc  <= 0: item "smoothness", the duration-weighted mean SPARC of the tool's
#                         movements is at least this (0 = smoothest; a minimum-jerk reach scores
#                         about -1.4; Balasubramanian et al. 2015)
#   organs                organ name (as in the scene) -> its rules:
#     safe_force_n            N > 0: the force above which pressing on the organ is unsafe
#                             (drawn on the force plot; "time above safe force" is measured)
#     max_time_above_safe_s   s >= 0: item "time_above_safe_force", the organ is held above its
#                             safe force for at most this in total (needs safe_force_n)
#     min_contact_s           s >= 0: item "contact_time", the organ is a target: it is touched
#                             for at least this in total
#   The items of an organ of the rubric that the session's scene does not have are not
#   applicable ("n/a": neither passed nor evaluated; warned); an organ of the session that the
#   rubric does not name has no safe force (warned).
# A session passes if every item that could be evaluated passes (smoothness is not evaluated
# when the tool never moved). The forces are those of the tissue on the tool (physics_step),
# before the device's own clamps (config/bridge.yaml: peak_force 3.3 N).
#
# The values below are teaching choices for gentle palpation, not clinical injury thresholds:
# the gallbladder's thin wall gets the lowest safe force, the liver (a target) must be explored.
name: default palpation rubric
contact_debounce_s: 0.05
max_duration_s: 900.0
max_peak_force_n: 3.0
min_smoothness_sparc: -4.0
organs:
  liver:
    safe_force_n: 1.5
    max_time_above_safe_s: 2.0
    min_contact_s: 2.0
  gallbladder:
    safe_force_n: 0.8
    max_time_above_safe_s: 0.5
  kidney:
    safe_force_n: 2.0
    max_time_above_safe_s: 1.0
