#include "test.h"

int t_case_failed;
int t_passed;
int t_failed;

int main(void)
{
    suite_pid();
    suite_sensing();
    suite_mixer();
    suite_sgsf();
    suite_localization();
    suite_vehicle();
    suite_protocol();
    suite_closed_loop();
    printf("%d passed, %d failed\n", t_passed, t_failed);
    return t_failed == 0 ? 0 : 1;
}
