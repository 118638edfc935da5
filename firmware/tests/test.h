/* Minimal host test harness: no framework, no allocation. */
#ifndef RFW_TEST_H
#define RFW_TEST_H

#include <math.h>
#include <stdio.h>

extern int t_case_failed;
extern int t_passed;
extern int t_failed;

#define CHECK(cond)                                                                \
    do {                                                                           \
        if (!(cond)) {                                                             \
            printf("  FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);               \
            t_case_failed = 1;                                                     \
        }                                                                          \
    } while (0)

#define CHECK_NEAR(a, b, tol)                                                      \
    do {                                                                           \
        double t_a_ = (double)(a), t_b_ = (double)(b);                             \
        if (!(fabs(t_a_ - t_b_) <= (double)(tol))) {                               \
            printf("  FAIL %s:%d: %s = %.9g, expected %s = %.9g (tol %g)\n",       \
                   __FILE__, __LINE__, #a, t_a_, #b, t_b_, (double)(tol));         \
            t_case_failed = 1;                                                     \
        }                                                                          \
    } while (0)

#define RUN(fn)                                                                    \
    do {                                                                           \
        t_case_failed = 0;                                                         \
        fn();                                                                      \
        if (t_case_failed) {                                                       \
            t_failed++;                                                            \
            printf("FAIL %s\n", #fn);                                              \
        } else {                                                                   \
            t_passed++;                                                            \
            printf("ok   %s\n", #fn);                                              \
        }                                                                          \
    } while (0)

void suite_pid(void);
void suite_sensing(void);
void suite_mixer(void);
void suite_sgsf(void);
void suite_localization(void);
void suite_vehicle(void);
void suite_protocol(void);
void suite_closed_loop(void);

#endif
