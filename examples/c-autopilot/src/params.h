/* The autopilot's parameters (autopilot/parameters.py): named doubles in protocol order, and the
 * controller configuration they give. */
#ifndef PARAMS_H
#define PARAMS_H

#include "control.h"

#define MAX_PARAMS (RIG_N_DEFAULTS + 3 * RIG_MAX_SECTIONS * 7)

typedef struct {
    int n;
    char names[MAX_PARAMS][RIG_PARAM_NAME_MAX + 1];
    double values[MAX_PARAMS];
} param_set;

typedef struct {
    pd_gains pd;
    fuzzy_layout fuzzy;
    int n_sections[3]; /* pitch, yaw, roll */
    filter_section sections[3][RIG_MAX_SECTIONS];
} controller_config;

void params_defaults(param_set *p);
int params_index(const param_set *p, const char *name); /* -1: none */
/* Read NAME VALUE lines (# comments); a name not yet in the set is added (a filter section's). */
int params_load(param_set *p, const char *path, char *why, size_t why_len);
/* Set one value after the checks of autopilot/parameters.py (bounds, read only, 0/1, a flyable
 * configuration with filters designed at rate_hz); 0, or -1 with why and nothing changed. */
int params_set(param_set *p, const char *name, double value, double rate_hz, char *why, size_t why_len);
/* The configuration of the set; 0, or -1 with why. */
int params_config(const param_set *p, controller_config *c, char *why, size_t why_len);
int config_design(const controller_config *c, double rate_hz, channel_filter out[3], char *why, size_t why_len);

#endif
