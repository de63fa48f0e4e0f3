/* The control laws, operation for operation as the Python autopilot's (see control.h). */
#include "control.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

double pd_law(const pd_gains *g, pd_state *s, double reference_rad, double angle_rad, double dt_s) {
    double error = reference_rad - angle_rad;
    double rate = g->on_measurement ? -(angle_rad - s->previous_angle_rad) / dt_s
                                    : (error - s->previous_error_rad) / dt_s;
    if (g->tau_s > 0.0) {
        /* First-order low-pass, backward Euler: stable for any dt. */
        double alpha = dt_s / (g->tau_s + dt_s);
        s->filtered_rate_rad_s += alpha * (rate - s->filtered_rate_rad_s);
        rate = s->filtered_rate_rad_s;
    }
    s->previous_error_rad = error;
    s->previous_angle_rad = angle_rad;
    return g->kp * error + g->kd_s * rate;
}

void pd_prime(pd_state *s, double reference_rad, double angle_rad) {
    s->previous_error_rad = reference_rad - angle_rad;
    s->previous_angle_rad = angle_rad;
    s->filtered_rate_rad_s = 0.0;
}

/* x between centers[*i] and centers[*i + 1], with membership 1 - w in set i and w in set i + 1. */
static double bracket(const double centers[RIG_N_SETS], double x, int *i) {
    if (x <= centers[0]) {
        *i = 0;
        return 0.0;
    }
    if (x >= centers[6]) {
        *i = 5;
        return 1.0;
    }
    *i = (x >= centers[1]) + (x >= centers[2]) + (x >= centers[3]) + (x >= centers[4]) + (x >= centers[5]);
    return (x - centers[*i]) / (centers[*i + 1] - centers[*i]);
}

double rule_surface(const fuzzy_layout *layout, double e, double de) {
    int i, j;
    double we = bracket(layout->error_centers_rad, e, &i);
    double wd = bracket(layout->error_rate_centers_rad_s, de, &j);
    double e0 = 1.0 - we, e1 = we, d0 = 1.0 - wd, d1 = wd;
    double m00 = e0 < d0 ? e0 : d0;
    double m01 = e0 < d1 ? e0 : d1;
    double m10 = e1 < d0 ? e1 : d0;
    double m11 = e1 < d1 ? e1 : d1;
    const double *row0 = RIG_TABLE_I[i], *row1 = RIG_TABLE_I[i + 1];
    double num = m00 * row0[j] + m01 * row0[j + 1] + m10 * row1[j] + m11 * row1[j + 1];
    return num / (m00 + m01 + m10 + m11);
}

double fuzzy_law(const fuzzy_layout *layout, double *previous_error_rad, double reference_rad, double angle_rad,
                 double dt_s) {
    double error = angle_rad - reference_rad; /* TABLE I as printed expects angle - reference */
    double rate = (error - *previous_error_rad) / dt_s;
    *previous_error_rad = error;
    return rule_surface(layout, error, rate);
}

/* p2 s^2 + p1 s + p0 with s = K (1 - z^-1) / (1 + z^-1), times (1 + z^-1)^2. */
static void bilinear2(const double p[3], double k, double out[3]) {
    double p2 = p[0] * k * k, p1 = p[1] * k, p0 = p[2];
    out[0] = p2 + p1 + p0;
    out[1] = 2.0 * (p0 - p2);
    out[2] = p2 - p1 + p0;
}

static double largest_root(const double a[3]) {
    double p = a[1] / a[0], q = a[2] / a[0], disc = p * p - 4.0 * q;
    if (disc < 0.0)
        return sqrt(q);
    double r1 = fabs((-p + sqrt(disc)) / 2.0), r2 = fabs((-p - sqrt(disc)) / 2.0);
    return r1 > r2 ? r1 : r2;
}

/* As FilterSection.check: the numbers each kind needs, positive (a notch's depth >= 0). */
static int section_check(const filter_section *s, char *why, size_t why_len) {
    const char *names[2] = {"frequency_rad_s", "width"};
    double values[2] = {s->frequency_rad_s, s->width};
    switch (s->kind) {
    case RIG_FILTER_NOTCH:
        if (!(isfinite(s->depth_db) && s->depth_db >= 0.0)) {
            snprintf(why, why_len, "depth_db: must be a number >= 0, got %g", s->depth_db);
            return -1;
        }
        break;
    case RIG_FILTER_LOW_PASS:
    case RIG_FILTER_ALL_PASS:
        names[1] = "damping_ratio", values[1] = s->damping_ratio;
        break;
    case RIG_FILTER_LEAD_LAG:
        names[0] = "zero_rad_s", values[0] = s->zero_rad_s, names[1] = "pole_rad_s", values[1] = s->pole_rad_s;
        break;
    default:
        return 0;
    }
    for (int i = 0; i < 2; i++) {
        if (!(isfinite(values[i]) && values[i] > 0.0)) {
            snprintf(why, why_len, "%s: must be a positive number, got %g", names[i], values[i]);
            return -1;
        }
    }
    return 0;
}

int filter_coefficients(const filter_section *s, double rate_hz, double out[5], char *why, size_t why_len) {
    if (section_check(s, why, why_len) != 0)
        return -1;
    if (s->kind == RIG_FILTER_RAW) {
        if (s->a[0] == 0.0 || largest_root(s->a) >= 1.0) {
            snprintf(why, why_len, "a raw section's poles are not inside the unit circle");
            return -1;
        }
        double a0 = s->a[0];
        out[0] = s->b[0] / a0, out[1] = s->b[1] / a0, out[2] = s->b[2] / a0;
        out[3] = s->a[1] / a0, out[4] = s->a[2] / a0;
        return 0;
    }
    double nyquist = RIG_PI * rate_hz;
    const double checked[3] = {s->frequency_rad_s, s->zero_rad_s, s->pole_rad_s};
    for (int i = 0; i < 3; i++) {
        if (checked[i] >= nyquist) {
            snprintf(why, why_len, "%g rad/s is not below Nyquist (%.1f rad/s at %g Hz)", checked[i], nyquist,
                     rate_hz);
            return -1;
        }
    }
    double w = s->frequency_rad_s, num[3], den[3], w_warp = w;
    switch (s->kind) {
    case RIG_FILTER_NOTCH: {
        double zp = s->width, zz = zp * pow(10.0, -s->depth_db / 20.0);
        num[0] = 1.0, num[1] = 2.0 * zz * w, num[2] = w * w;
        den[0] = 1.0, den[1] = 2.0 * zp * w, den[2] = w * w;
        break;
    }
    case RIG_FILTER_LOW_PASS:
        num[0] = 0.0, num[1] = 0.0, num[2] = w * w;
        den[0] = 1.0, den[1] = 2.0 * s->damping_ratio * w, den[2] = w * w;
        break;
    case RIG_FILTER_ALL_PASS:
        num[0] = 1.0, num[1] = -2.0 * s->damping_ratio * w, num[2] = w * w;
        den[0] = 1.0, den[1] = 2.0 * s->damping_ratio * w, den[2] = w * w;
        break;
    case RIG_FILTER_LEAD_LAG:
        num[0] = 0.0, num[1] = 1.0 / s->zero_rad_s, num[2] = 1.0;
        den[0] = 0.0, den[1] = 1.0 / s->pole_rad_s, den[2] = 1.0;
        w_warp = sqrt(s->zero_rad_s * s->pole_rad_s);
        break;
    default:
        snprintf(why, why_len, "unknown filter kind %d", s->kind);
        return -1;
    }
    double k = w_warp / tan(0.5 * w_warp / rate_hz), n[3], d[3];
    if (num[0] == 0.0 && den[0] == 0.0) { /* first order: s = K (1 - z^-1) / (1 + z^-1) once */
        n[0] = num[1] * k + num[2], n[1] = num[2] - num[1] * k, n[2] = 0.0;
        d[0] = den[1] * k + den[2], d[1] = den[2] - den[1] * k, d[2] = 0.0;
    } else {
        bilinear2(num, k, n);
        bilinear2(den, k, d);
    }
    out[0] = n[0] / d[0], out[1] = n[1] / d[0], out[2] = n[2] / d[0];
    out[3] = d[1] / d[0], out[4] = d[2] / d[0];
    return 0;
}

void filter_passes(channel_filter *f) {
    static const double identity[5] = {1.0, 0.0, 0.0, 0.0, 0.0};
    f->passes = 1;
    for (int i = 0; i < f->n; i++)
        for (int j = 0; j < 5; j++)
            f->passes &= f->sos[i][j] == identity[j];
}

double filter_step(channel_filter *f, double x) {
    if (f->passes)
        return x; /* as the Python autopilot: an identity cascade leaves its states alone */
    for (int i = 0; i < f->n; i++) {
        const double *c = f->sos[i];
        double y = c[0] * x + f->state[i][0];
        f->state[i][0] = c[1] * x - c[3] * y + f->state[i][1];
        f->state[i][1] = c[2] * x - c[4] * y;
        x = y;
    }
    return x;
}

void filter_settle(channel_filter *f, double x) {
    for (int i = 0; i < f->n; i++) {
        const double *c = f->sos[i];
        double y = x * (c[0] + c[1] + c[2]) / (1.0 + c[3] + c[4]);
        f->state[i][0] = y - c[0] * x;
        f->state[i][1] = c[2] * x - c[4] * y;
        x = y;
    }
}

void guidance_add(guidance_schedule *g, guidance item) {
    guidance kept[RIG_GUIDANCE_MAX_PENDING + 1];
    int n = 0;
    for (int i = 0; i < g->n; i++) /* it replaces one that applies from the same time */
        if (g->by_from[i].from_time_us != item.from_time_us)
            kept[n++] = g->by_from[i];
    int at = n++;
    while (at > 0 && kept[at - 1].from_time_us > item.from_time_us) {
        kept[at] = kept[at - 1];
        at--;
    }
    kept[at] = item;
    int drop = n > RIG_GUIDANCE_MAX_PENDING ? n - RIG_GUIDANCE_MAX_PENDING : 0; /* the earliest-applying go */
    memcpy(g->by_from, kept + drop, (size_t)(n - drop) * sizeof item);
    g->n = n - drop;
}

const guidance *guidance_at(guidance_schedule *g, uint64_t sim_time_us) {
    int current = -1;
    for (int i = 0; i < g->n && g->by_from[i].from_time_us <= sim_time_us; i++)
        current = i;
    if (current < 0)
        return NULL;
    if (current > 0) { /* states only move forward: these cannot apply again */
        memmove(&g->by_from[0], &g->by_from[current], (size_t)(g->n - current) * sizeof g->by_from[0]);
        g->n -= current;
    }
    return &g->by_from[0];
}
