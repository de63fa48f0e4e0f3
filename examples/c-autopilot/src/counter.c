/* The rolling counter check (see counter.h). */
#include "counter.h"

#include "rig_autopilot.h"

int counter_ok(counter_check *c, int counter) {
    if (!c->has_last) {
        c->has_last = 1, c->last = counter;
        return 1;
    }
    int delta = ((counter - c->last) % c->modulus + c->modulus) % c->modulus;
    if (delta >= 1 && delta <= c->max_jump) {
        c->last = counter, c->run_length = 0;
        return 1;
    }
    if (c->has_run && c->run_length && ((counter - c->run_last) % c->modulus + c->modulus) % c->modulus == 1)
        c->run_length++;
    else
        c->run_length = 1;
    c->has_run = 1, c->run_last = counter;
    if (c->run_length >= RIG_SEQUENCE_RESYNC_AFTER) {
        c->last = counter, c->run_length = 0;
        return 1;
    }
    return 0;
}
