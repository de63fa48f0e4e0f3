/* Parameters: the table of autopilot/parameters.py, and the configuration it gives. */
#include "params.h"

#include <ctype.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

void params_defaults(param_set *p) {
    p->n = RIG_N_DEFAULTS;
    for (int i = 0; i < RIG_N_DEFAULTS; i++) {
        snprintf(p->names[i], sizeof p->names[i], "%s", RIG_DEFAULTS[i].name);
        p->values[i] = RIG_DEFAULTS[i].value;
    }
}

int params_index(const param_set *p, const char *name) {
    for (int i = 0; i < p->n; i++)
        if (strcmp(p->names[i], name) == 0)
            return i;
    return -1;
}

static double value_of(const param_set *p, const char *name, int *missing) {
    int i = params_index(p, name);
    if (i < 0) {
        *missing = 1;
        return 0.0;
    }
    return p->values[i];
}

static const rig_bounds *bounds_named(const char *key) {
    for (size_t i = 0; i < sizeof RIG_BOUNDS / sizeof RIG_BOUNDS[0]; i++)
        if (strcmp(RIG_BOUNDS[i].suffix, key) == 0)
            return &RIG_BOUNDS[i];
    return NULL;
}

/* Bounds as autopilot/parameters.py finds them: the name itself, FZ_ less its digits, or the
 * suffix after the first '_' less a trailing 0-2. */
static const rig_bounds *bounds_of(const char *name) {
    const rig_bounds *b = bounds_named(name);
    if (b != NULL)
        return b;
    char key[RIG_PARAM_NAME_MAX + 1];
    int fuzzy = strncmp(name, "FZ_", 3) == 0;
    const char *underscore = strchr(name, '_');
    if (underscore == NULL)
        return NULL;
    snprintf(key, sizeof key, "%s", fuzzy ? name : underscore + 1);
    size_t n = strlen(key);
    while (n > 0 && (fuzzy ? isdigit((unsigned char)key[n - 1]) : key[n - 1] >= '0' && key[n - 1] <= '2'))
        key[--n] = '\0';
    return bounds_named(key);
}

int params_config(const param_set *p, controller_config *c, char *why, size_t why_len) {
    int missing = 0;
    memset(c, 0, sizeof *c);
    c->pd.kp = value_of(p, "PD_KP", &missing);
    c->pd.kd_s = value_of(p, "PD_KD", &missing);
    c->pd.tau_s = value_of(p, "PD_TAU", &missing);
    c->pd.on_measurement = value_of(p, "PD_ON_MEAS", &missing) == 1.0;
    double e_scale = value_of(p, "FZ_E_SCALE", &missing), de_scale = value_of(p, "FZ_DE_SCALE", &missing);
    char name[RIG_PARAM_NAME_MAX + 8];
    for (int i = 0; i < RIG_N_SETS; i++) {
        snprintf(name, sizeof name, "FZ_E%d", i);
        c->fuzzy.error_centers_rad[i] = value_of(p, name, &missing) * e_scale;
        snprintf(name, sizeof name, "FZ_DE%d", i);
        c->fuzzy.error_rate_centers_rad_s[i] = value_of(p, name, &missing) * de_scale;
    }
    if (missing) {
        snprintf(why, why_len, "the PD_ and FZ_ parameters are incomplete");
        return -1;
    }
    for (int i = 1; i < RIG_N_SETS; i++) {
        if (!(c->fuzzy.error_centers_rad[i] > c->fuzzy.error_centers_rad[i - 1]) ||
            !(c->fuzzy.error_rate_centers_rad_s[i] > c->fuzzy.error_rate_centers_rad_s[i - 1])) {
            snprintf(why, why_len, "the fuzzy set centres must be strictly increasing");
            return -1;
        }
    }
    for (int ch = 0; ch < 3; ch++) {
        for (int j = 0; j < RIG_MAX_SECTIONS; j++) {
            snprintf(name, sizeof name, "F%c%d_KIND", RIG_CHANNEL_LETTERS[ch], j + 1);
            int k = params_index(p, name);
            if (k < 0)
                break;
            filter_section *s = &c->sections[ch][j];
            s->kind = (int)p->values[k];
            if (s->kind < 1 || s->kind > RIG_FILTER_RAW || (double)s->kind != p->values[k]) {
                snprintf(why, why_len, "%s: %g is not a filter kind", name, p->values[k]);
                return -1;
            }
            for (int m = 0; RIG_SECTION_SUFFIXES[s->kind - 1][m] != NULL; m++) {
                const char *suffix = RIG_SECTION_SUFFIXES[s->kind - 1][m];
                snprintf(name, sizeof name, "F%c%d_%s", RIG_CHANNEL_LETTERS[ch], j + 1, suffix);
                missing = 0;
                double v = value_of(p, name, &missing);
                if (missing) {
                    snprintf(why, why_len, "%s: missing (the section's kind needs it)", name);
                    return -1;
                }
                if (strcmp(suffix, "FREQ") == 0) s->frequency_rad_s = v;
                else if (strcmp(suffix, "DEPTH") == 0) s->depth_db = v;
                else if (strcmp(suffix, "WIDTH") == 0) s->width = v;
                else if (strcmp(suffix, "DAMP") == 0) s->damping_ratio = v;
                else if (strcmp(suffix, "ZERO") == 0) s->zero_rad_s = v;
                else if (strcmp(suffix, "POLE") == 0) s->pole_rad_s = v;
                else if (suffix[0] == 'B') s->b[suffix[1] - '0'] = v;
                else s->a[suffix[1] - '0'] = v;
            }
            c->n_sections[ch] = j + 1;
        }
    }
    return 0;
}

int config_design(const controller_config *c, double rate_hz, channel_filter out[3], char *why, size_t why_len) {
    for (int ch = 0; ch < 3; ch++) {
        memset(&out[ch], 0, sizeof out[ch]);
        out[ch].n = c->n_sections[ch];
        for (int j = 0; j < c->n_sections[ch]; j++) {
            char problem[160];
            if (filter_coefficients(&c->sections[ch][j], rate_hz, out[ch].sos[j], problem, sizeof problem) != 0) {
                snprintf(why, why_len, "filter F%c%d: %s", RIG_CHANNEL_LETTERS[ch], j + 1, problem);
                return -1;
            }
        }
        filter_passes(&out[ch]);
    }
    return 0;
}

static int check_value(const char *name, double value, char *why, size_t why_len) {
    const rig_bounds *b = bounds_of(name);
    if (b == NULL) {
        snprintf(why, why_len, "%s: no such parameter", name);
        return -1;
    }
    if (!isfinite(value)) {
        snprintf(why, why_len, "%s: %g is not a number", name, value);
        return -1;
    }
    if (!(b->minimum <= value && value <= b->maximum)) {
        snprintf(why, why_len, "%s: %g is outside [%g, %g]", name, value, b->minimum, b->maximum);
        return -1;
    }
    if (strcmp(name, "PD_ON_MEAS") == 0 && value != 0.0 && value != 1.0) {
        snprintf(why, why_len, "%s: %g must be 0 or 1", name, value);
        return -1;
    }
    return 0;
}

int params_set(param_set *p, const char *name, double value, double rate_hz, char *why, size_t why_len) {
    int i = params_index(p, name);
    if (i < 0) {
        snprintf(why, why_len, "%s: no such parameter", name);
        return -1;
    }
    size_t n = strlen(name);
    if (n > 5 && strcmp(name + n - 5, "_KIND") == 0) {
        snprintf(why, why_len, "%s: read only (a section's kind is set by the configuration file)", name);
        return -1;
    }
    if (check_value(name, value, why, why_len) != 0)
        return -1;
    double old = p->values[i];
    p->values[i] = value;
    controller_config c;
    channel_filter f[3];
    if (params_config(p, &c, why, why_len) != 0 || config_design(&c, rate_hz, f, why, why_len) != 0) {
        p->values[i] = old;
        return -1;
    }
    return 0;
}

int params_load(param_set *p, const char *path, char *why, size_t why_len) {
    FILE *fh = fopen(path, "r");
    if (fh == NULL) {
        snprintf(why, why_len, "%s: cannot open the parameter file", path);
        return -1;
    }
    char line[256];
    int lineno = 0;
    while (fgets(line, sizeof line, fh) != NULL) {
        lineno++;
        char name[64], extra[8];
        double value;
        char *hash = strchr(line, '#');
        if (hash != NULL)
            *hash = '\0';
        char text[64];
        int got = sscanf(line, "%63s %63s %7s", name, text, extra);
        if (got <= 0)
            continue;
        char *end = text;
        value = got >= 2 ? strtod(text, &end) : 0.0;
        if (got == 2 && *end != '\0') {
            snprintf(why, why_len, "%s line %d: %s: %s is not a number", path, lineno, name, text);
            fclose(fh);
            return -1;
        }
        if (got != 2 || strlen(name) > RIG_PARAM_NAME_MAX) {
            snprintf(why, why_len, "%s line %d: expected NAME VALUE (a name of at most %d characters)", path, lineno,
                     RIG_PARAM_NAME_MAX);
            fclose(fh);
            return -1;
        }
        if (check_value(name, value, why, why_len) != 0) {
            char inner[200];
            snprintf(inner, sizeof inner, "%s", why);
            snprintf(why, why_len, "%s line %d: %s", path, lineno, inner);
            fclose(fh);
            return -1;
        }
        int i = params_index(p, name);
        if (i < 0) {
            if (name[0] != 'F' || strncmp(name, "FZ_", 3) == 0 || p->n == MAX_PARAMS) {
                snprintf(why, why_len, "%s line %d: %s: no such parameter", path, lineno, name);
                fclose(fh);
                return -1;
            }
            i = p->n++;
            snprintf(p->names[i], sizeof p->names[i], "%s", name);
        }
        p->values[i] = value;
    }
    fclose(fh);
    return 0;
}
