# GEM's continuous 4D semantic Gaussian world, as packed arrays (one entry per primitive, row-major).
#
# Any downstream tool can slice it at a time t (seconds after header.stamp):
#   mean(t)    = means + (vel_ego + alpha * vel_dyn) * (t - t_anchor)
#   cov        = R S S^T R^T   (R from rotations, S = diag(scales)), the same at every t
#   opacity(t) = opacity * exp(-(t - t_anchor)^2 / (2 sigma_t^2))
# and splat it: occupancy(x) = 1 - prod_i (1 - opacity_i(t) g_i(x)).
# mean(t) above is in the ego frame at time t (static primitives carry an ego-induced velocity vel_ego).
# In the ego frame at the observation (header.frame_id at header.stamp, where TF puts it) the primitive is at
#   mean_obs(t) = means - (vel_ego + alpha * vel_dyn) * t_anchor + alpha * vel_dyn * t
# (the static world stays put, only dynamic motion remains): what gem_node's occupancy clouds show.

# stamp: the observation the world was inferred from (t = 0); frame_id: the ego frame (base_link).
std_msgs/Header header

uint32 num_gaussians      # Q
float32 horizon           # s: the forecast horizon the model was trained for (queries in [0, horizon])
string[] class_names      # C names, Occ3D order (index 17 = free)

float32[] means           # [Q*3] spatial mean mu_s (x, y, z), m: position at t = t_anchor, ego frame at t_anchor
float32[] t_anchor        # [Q]   temporal anchor mu_t, s after header.stamp
float32[] vel_ego         # [Q*3] ego-induced (scene) velocity (vx, vy, 0), m/s
float32[] vel_dyn         # [Q*3] dynamic velocity (vx, vy, 0), m/s, scaled by alpha
float32[] alpha           # [Q]   dynamic weight in [0, 1]: probability of a dynamic class
float32[] scales          # [Q*3] axis scales (sx, sy, sz), m
float32[] rotations       # [Q*4] unit quaternion (x, y, z, w), ROS order
float32[] sigma_t         # [Q]   temporal scale sigma_t, s
float32[] opacity         # [Q]   opacity o in (0, 1)
float32[] class_probs     # [Q*C] class probabilities (softmax of the class logits)
