/* The control laws of the rig's autopilot in C99: the paper's PD and fuzzy PD, the structural
 * filters and the guidance schedule. Pure: numbers in, numbers out, no I/O.
 *
 * Each function is the Python autopilot's (autopilot/pd.py, fuzzy.py, filters.py, guidance.py)
 * written operation for operation in double precision, so the same inputs give the same bits
 * (built with -ffp-contract=off: a fused multiply-add would round differently). */
#ifndef CONTROL_H
#define CONTROL_H

#include <stddef.h>
#include <stdint.h>

#include "rig_autopilot.h"

typedef struct {
    double kp, kd_s, tau_s;
    int on_measurement;
} pd_gains;

typedef struct {
    double previous_error_rad, previous_angle_rad, filtered_rate_rad_s;
} pd_state;

/* u = kp e + kd de/dt, e = reference - angle; moves the state to this sample's. */
double pd_law(const pd_gains *g, pd_state *s, double reference_rad, double angle_rad, double dt_s);
void pd_prime(pd_state *s, double reference_rad, double angle_rad);

typedef struct {
    double error_centers_rad[RIG_N_SETS], error_rate_centers_rad_s[RIG_N_SETS];
} fuzzy_layout;

/* F(e, de) of TABLE I: min for AND, centre average; inputs clamped to the outer centres. */
double rule_surface(const fuzzy_layout *layout, double e, double de);
/* u = F(angle - reference, d/dt of that); *previous_error_rad moves to this sample's. */
double fuzzy_law(const fuzzy_layout *layout, double *previous_error_rad, double reference_rad, double angle_rad,
                 double dt_s);

typedef struct {
    int kind; /* RIG_FILTER_NOTCH ... RIG_FILTER_RAW */
    double frequency_rad_s, depth_db, width, damping_ratio, zero_rad_s, pole_rad_s;
    double b[3], a[3];
} filter_section;

typedef struct {
    int n;
    int passes; /* every section the identity: the input passes untouched, the states too */
    double sos[RIG_MAX_SECTIONS][5]; /* b0 b1 b2 a1 a2 (a0 = 1) */
    double state[RIG_MAX_SECTIONS][2];
} channel_filter;

/* (b0, b1, b2, a1, a2) of a section at rate_hz; 0, or -1 with why (a frequency not below
 * Nyquist, an unstable raw section). */
int filter_coefficients(const filter_section *s, double rate_hz, double out[5], char *why, size_t why_len);
double filter_step(channel_filter *f, double x);   /* transposed direct form II, states in place */
void filter_passes(channel_filter *f);             /* set f->passes from its coefficients */
void filter_settle(channel_filter *f, double x);   /* the states of the steady state of input x */

typedef struct {
    double pitch_rad, yaw_rad, roll_rad;
    uint64_t from_time_us;
} guidance;

typedef struct {
    guidance by_from[RIG_GUIDANCE_MAX_PENDING]; /* ascending from_time_us, one per from_time_us */
    int n;
} guidance_schedule;

void guidance_add(guidance_schedule *g, guidance item);
/* The guidance that applies to a state at sim_time_us, or NULL; drops what can never apply again. */
const guidance *guidance_at(guidance_schedule *g, uint64_t sim_time_us);

#endif
