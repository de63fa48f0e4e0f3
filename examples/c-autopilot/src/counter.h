/* A sender's rolling counter as a receiver checks it (protocols/e2e.py CounterCheck): a CAN frame
 * id's alive counter (modulus 16, jumps up to 7) or a MAVLink sender's packet sequence (256, 128). */
#ifndef COUNTER_H
#define COUNTER_H

#include <stdint.h>

typedef struct {
    int modulus, max_jump;
    int has_last, has_run, run_length;
    int last, run_last;
} counter_check;

/* 1 if `counter` is accepted: 1 to max_jump ahead of the last; a sender that restarted is followed
 * after three refused counters in a row that advance by one. */
int counter_ok(counter_check *c, int counter);

#endif
